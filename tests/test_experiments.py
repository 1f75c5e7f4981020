"""The paper's experiments as protocols: Table 2's aggregation from run summaries, its refusals, and a CPU
smoke run of DP and disaggregated tiny trainings that prints the table."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
import table2  # noqa: E402

SCRIPT = Path(table2.__file__)


def _summary(path: Path, adr_inc: float, full: bool, sr: float) -> None:
  path.mkdir(parents=True)
  (path / "summary.json").write_text(json.dumps({"adr_inc": adr_inc, "full_adr": full, "success_rate": sr}))


def test_the_table_aggregates_seeds_into_the_papers_columns(tmp_path):
  for seed, (inc, sr) in enumerate([(1.0, 0.4), (0.5, 0.2)]):
    _summary(table2.run_dir(tmp_path, "160x120", "disagg", seed), inc, inc == 1.0, sr)
    _summary(table2.run_dir(tmp_path, "160x120", "dp", seed), 0.25, False, 0.1)
  args = table2.parse(["--resolutions", "160x120", "--dp-envs", "4096", "--disagg-envs", "8400", "--seeds", "0", "1",
                       "--out", str(tmp_path)])
  text, rows = table2.table(args, {("160x120", "dp"): 4096, ("160x120", "disagg"): 8400})
  assert "| 160x120 | disagg | 8400 | 2 | 0.750 +- 0.354 | 50 | 0.300 +- 0.141 |" in text
  assert rows[0]["mode"] == "dp" and rows[0]["full_adr_percent"] == 0.0


def test_an_impossible_split_and_a_missing_run_are_refused(tmp_path):
  with pytest.raises(ValueError, match="10 envs in disagg on 4 GPUs: must be divisible by its 3"):
    table2.topology("disagg", 10, 4)
  assert table2.topology("dp", 4096, 4) == ["--sims", "0", "--learners", "4", "--num-envs", "1024"]
  assert table2.topology("disagg", 8400, 4) == ["--sims", "3", "--num-envs", "2800"]
  args = table2.parse(["--resolutions", "160x120", "--dp-envs", "8", "--disagg-envs", "9", "--seeds", "0",
                       "--out", str(tmp_path)])
  with pytest.raises(ValueError, match="no summary.json"):
    table2.table(args, {("160x120", "dp"): 8})


def test_the_table2_protocol_runs_dp_and_disaggregated_tiny_runs_on_cpu(tmp_path):
  """Two `disagg train` launches of two ranks each (about 1.5 min on two cores: process start-up and the
  simulators' build dominate, a toy task is hardly faster). The disaggregated one is the suite's depth grasp
  run over the wire: its uint16 depth images reach the learner."""
  done = subprocess.run([sys.executable, str(SCRIPT), "--quick", "--out", str(tmp_path)], capture_output=True,
                        text=True, timeout=600)
  assert done.returncode == 0, done.stderr[-3000:]
  assert "| 80x60 | dp | 4 | 1 |" in done.stdout and "| 80x60 | disagg | 4 | 1 |" in done.stdout
  rows = json.loads((tmp_path / "table.json").read_text())
  assert [r["mode"] for r in rows] == ["dp", "disagg"] and all(len(r["adr_inc"]) == 1 for r in rows)
  for mode in ("dp", "disagg"):
    assert (tmp_path / "80x60" / mode / "seed0" / "last.pt").is_file()
  state = torch.load(tmp_path / "80x60" / "disagg" / "seed0" / "last.pt", weights_only=False)
  assert state["iteration"] == 1 and state["spec"]["num_envs"] == 4
  assert any(o["name"] == "depth" and o["dtype"] == "uint16" and tuple(o["shape"]) == (1, 60, 80)
             for o in state["spec"]["obs"]), state["spec"]


def test_the_capacity_protocol_prints_table1_from_saved_figures(tmp_path, capsys):
  import capacity

  figures = Path(__file__).resolve().parents[1] / "benchmarks" / "figures"
  out = tmp_path / "capacity"
  assert capacity.main(["--from", str(figures / "plan_cpu_160x120.json"), str(figures / "plan_cpu_320x240.json"),
                        "--out", str(out)]) == 0
  text = capsys.readouterr().out
  assert "| 160x120 | 112,560 | 4,096 | 45,717 | 8,400 | 2+2: 91,488 |" in text  # the figures' plan, the paper's
  assert "| 320x240 | 30,624 | 1,024 | 11,661 | 2,100 | 2+2: 23,340 |" in text
  rows = json.loads((out / "table.json").read_text())
  assert {(r["resolution"], r["mode"]) for r in rows} >= {("160x120", "DP"), ("160x120", "3+1"), ("320x240", "2+2")}
  assert len(rows) == 2 * 7  # DP and the six splits S + L <= 4, per resolution
  assert (out / "table.md").read_text().strip() == text.split("[capacity]")[0].strip()


def test_the_capacity_protocol_refuses_a_figure_count_or_a_file_of_another_resolution(tmp_path, capsys):
  import capacity

  figures = Path(__file__).resolve().parents[1] / "benchmarks" / "figures"
  with pytest.raises(SystemExit, match="give one file per resolution"):
    capacity.main(["--from", str(figures / "plan_cpu_160x120.json"), "--out", str(tmp_path / "a")])
  with pytest.raises(SystemExit, match="figures of --resolution 160x120, not 320x240"):
    capacity.main(["--from", str(figures / "plan_cpu_160x120.json"), str(figures / "plan_cpu_160x120.json"),
                   "--out", str(tmp_path / "b")])
  assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_the_distill_teachers_protocol_runs_both_teacher_kinds_on_the_toy(tmp_path):
  """--smoke: a depth-image teacher and a state (vector) teacher of the PixelReachDistill toy, each trained
  and distilled for 2 iterations (four CPU processes, about 45 s on two cores); the table and the plot."""
  script = Path(__file__).resolve().parents[1] / "experiments" / "distill_teachers.py"
  done = subprocess.run([sys.executable, str(script), "--smoke", "--out", str(tmp_path)], capture_output=True,
                        text=True, timeout=600)
  assert done.returncode == 0, done.stderr[-3000:]
  assert "| depth | 1 |" in done.stdout and "| state | 1 |" in done.stdout
  rows = json.loads((tmp_path / "table.json").read_text())
  assert [r["teacher"] for r in rows] == ["depth", "state"] and all(len(r["return_student"]) == 1 for r in rows)
  for kind, group in (("depth", "depth"), ("state", "object")):
    teacher = torch.load(tmp_path / "teachers" / kind / "seed0" / "last.pt", weights_only=False)
    assert group in teacher["groups"]["actor"]
    student = torch.load(tmp_path / "students" / kind / "seed0" / "last.pt", weights_only=False)
    assert student["kind"] == "student" and student["teacher"]["groups"] == teacher["groups"]["actor"]
  assert (tmp_path / "students.png").stat().st_size > 0

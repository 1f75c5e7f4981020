"""Simulator ranks and learner ranks over torch.distributed (gloo, CPU): equivalence, faults, launch."""

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import torch

TOY = ["--task", "Disagg-Toy-Memory", "--device", "cpu", "--learner.model.actor-rnn-hidden", "32",
       "--learner.model.critic-rnn-hidden", "32"]


def disagg(*args, timeout=300):
  return subprocess.run([sys.executable, "-m", "disagg.cli", *args], capture_output=True, text=True, timeout=timeout)


def params(path: Path) -> dict:
  return torch.load(path, weights_only=False)["policy"]


@pytest.fixture(scope="module")
def one_process(tmp_path_factory):
  """Policy parameters of one process with all 8 envs after 3 iterations, per extra flag set (trained once)."""
  runs = {}

  def get(*flags: str) -> dict:
    if flags not in runs:
      log_dir = tmp_path_factory.mktemp("whole")
      whole = disagg("train", *TOY, *flags, "--num-envs", "8", "--iterations", "3", "--log-dir", str(log_dir))
      assert whole.returncode == 0, whole.stderr[-3000:]
      runs[flags] = params(log_dir / "last.pt")
    return runs[flags]

  return get


def assert_close_params(a: dict, b: dict) -> None:
  """Equal within the tolerance of a floating-point all-reduce."""
  for name in a:
    torch.testing.assert_close(a[name].float(), b[name].float(), rtol=1e-5, atol=1e-5, msg=name)


def test_two_simulators_match_one_process_bitwise(tmp_path, one_process):
  split = disagg("train", *TOY, "--sims", "2", "--num-envs", "4", "--iterations", "3", "--log-dir", str(tmp_path / "s"))
  assert split.returncode == 0, split.stderr[-3000:]
  assert "rank   1  sim" in split.stdout and "8 envs served" in split.stdout
  a, b = params(tmp_path / "s" / "last.pt"), one_process()
  for name in a:
    assert torch.equal(a[name], b[name]), name


def test_pipelined_simulators_learn_the_same_as_one_process(tmp_path, one_process):
  """--pipeline 2: each sim steps its envs in two halves, the learner infers phase by phase; the learning is
  the same (same noise, same storage slots), up to the floating-point effect of half-size forward batches."""
  split = disagg("train", *TOY, "--sims", "2", "--pipeline", "2", "--num-envs", "4", "--iterations", "3",
                 "--log-dir", str(tmp_path / "p"))
  assert split.returncode == 0, split.stderr[-3000:]
  assert "(2 x 2, pipelined)" in split.stdout
  assert_close_params(params(tmp_path / "p" / "last.pt"), one_process())
  assert torch.load(tmp_path / "p" / "last.pt", weights_only=False)["iteration"] == 3


def test_pipeline_needs_simulators_and_divisible_envs():
  colocated = disagg("train", *TOY, "--pipeline", "2", "--num-envs", "4", "--iterations", "1")
  assert colocated.returncode == 2 and "--pipeline 2: needs simulator ranks" in colocated.stderr
  odd = disagg("train", *TOY, "--sims", "2", "--pipeline", "2", "--num-envs", "5", "--iterations", "1")
  assert odd.returncode == 2 and "--num-envs 5 with --pipeline 2" in odd.stderr


def test_data_parallel_matches_one_process_within_allreduce_tolerance(tmp_path, one_process):
  one_batch = ["--learner.ppo.num-minibatches", "1"]  # the same mini-batch contents on both sides
  dp = disagg("train", *TOY, *one_batch, "--learners", "2", "--num-envs", "4", "--iterations", "3",
              "--log-dir", str(tmp_path / "dp"))
  assert dp.returncode == 0, dp.stderr[-3000:]
  assert_close_params(params(tmp_path / "dp" / "last.pt"), one_process(*one_batch))


def test_multi_node_form_under_torchrun_matches_one_process(tmp_path, one_process):
  """Two torchrun "nodes" on this machine, each 1 sim + 1 learner (the learners all-reduce): the same
  training as one process with all the envs, within the tolerance of a floating-point all-reduce."""
  from disagg.runtime.launch import free_port

  one_batch = ["--learner.ppo.num-minibatches", "1"]
  args = [*TOY, *one_batch, "--sims", "1", "--learners", "2", "--num-envs", "4", "--iterations", "3",
          "--log-dir", str(tmp_path / "nodes")]
  port = free_port()
  nodes = [subprocess.Popen([sys.executable, "-m", "torch.distributed.run", "--nnodes", "2", "--node-rank", str(r),
                             "--nproc-per-node", "2", "--master-addr", "127.0.0.1", "--master-port", str(port),
                             "-m", "disagg.train", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
           for r in range(2)]
  try:
    outs = [p.communicate(timeout=300) for p in nodes]
  finally:
    for p in nodes:
      if p.poll() is None:
        p.kill()
  assert all(p.returncode == 0 for p in nodes), [err[-2000:] for _, err in outs]
  assert_close_params(params(tmp_path / "nodes" / "last.pt"), one_process(*one_batch))


def test_disaggregated_depth_grasp_run(tmp_path):
  run = disagg("train", "--task", "Disagg-Grasp-KukaAllegro-Depth", "--sims", "2", "--num-envs", "8",
               "--resolution", "80x60", "--iterations", "2", "--device", "cpu", "--log-dir", str(tmp_path),
               "--learner.ppo.epochs", "1", "--learner.ppo.num-minibatches", "1", timeout=600)
  assert run.returncode == 0, run.stderr[-3000:]
  state = torch.load(tmp_path / "last.pt", weights_only=False)
  assert state["iteration"] == 2 and state["spec"]["num_envs"] == 16
  assert any(o["name"] == "depth" and o["dtype"] == "uint16" for o in state["spec"]["obs"])


def _ranks(args, world, port):
  env = {**os.environ, "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port), "WORLD_SIZE": str(world)}
  return [subprocess.Popen([sys.executable, "-m", "disagg.cli", "train", *args], env={**env, "RANK": str(r)},
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for r in range(world)]


def _wait_for_events(log_dir: Path, seconds: float = 180) -> None:
  deadline = time.time() + seconds
  while not list(log_dir.glob("events.out.tfevents.*")) and time.time() < deadline:
    time.sleep(0.5)
  assert list(log_dir.glob("events.out.tfevents.*")), "the learner never started"


@pytest.mark.parametrize("pipeline", [1, 2])
def test_killed_simulator_makes_the_learner_checkpoint_and_exit_naming_it(tmp_path, pipeline):
  from disagg.runtime.launch import free_port

  log_dir = tmp_path / "run"
  args = [*TOY, "--sims", "2", "--pipeline", str(pipeline), "--num-envs", "4", "--iterations", "100000",
          "--step-timeout", "10", "--log-dir", str(log_dir)]
  procs = _ranks(args, 3, free_port())
  try:
    _wait_for_events(log_dir)
    time.sleep(2.0)
    procs[2].send_signal(signal.SIGKILL)
    start = time.time()
    _, err = procs[0].communicate(timeout=60)
    assert time.time() - start < 40, "the learner should notice within the step timeout"
    assert procs[0].returncode not in (0, None)
    assert "sim rank 2" in err, err[-2000:]
    procs[1].communicate(timeout=60)
    assert procs[1].returncode is not None, "no rank may be left hanging"
  finally:
    for p in procs:
      if p.poll() is None:
        p.kill()
  iteration = torch.load(log_dir / "last.pt", weights_only=False)["iteration"]
  resumed = disagg("train", *TOY, "--sims", "2", "--pipeline", str(pipeline), "--num-envs", "4",
                   "--iterations", str(iteration + 1),
                   "--log-dir", str(log_dir), "--resume", str(log_dir / "last.pt"))
  assert resumed.returncode == 0, resumed.stderr[-3000:]
  assert torch.load(log_dir / "last.pt", weights_only=False)["iteration"] == iteration + 1


HANDSHAKE = textwrap.dedent("""
  import os, sys, datetime, torch, torch.distributed as dist
  from disagg.envs.spec import EnvSpec, ObsSpec
  from disagg.runtime.handshake import HandshakeError, learner_handshake, sim_handshake
  rank, case = int(os.environ["RANK"]), os.environ["CASE"]
  odd = rank == 2  # the sim that differs, in the way `case` names
  dist.init_process_group("gloo", rank=rank, world_size=3, timeout=datetime.timedelta(seconds=60))
  res = (1, 120, 160) if odd and case == "shape" else (1, 60, 80)
  spec = EnvSpec(obs=(ObsSpec("proprio", (7,), "float32"), ObsSpec("depth", res, "uint16")), action_dim=11,
                 num_envs=5 if odd and case == "envs" else 4, episode_length=600)
  try:
    if rank == 0:
      learner_handshake((1, 2), "cpu")
    else:
      sim_handshake(spec, 0, "cpu", phases=2 if odd and case == "phases" else 1)
    print("accepted")
  except HandshakeError as err:
    print("refused:", err)
""")


@pytest.mark.parametrize("case, named", [
  ("shape", "observation group depth shape (1, 120, 160) (expected (1, 60, 80))"),
  ("envs", "num_envs 5 per phase (expected 4"),
  ("phases", "pipeline phases 2 (the learner runs --pipeline 1)"),
])
def test_mismatched_simulator_spec_is_refused_at_the_handshake(tmp_path, case, named):
  from disagg.runtime.launch import free_port

  script = tmp_path / "handshake.py"
  script.write_text(HANDSHAKE)
  env = {**os.environ, "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(free_port()), "CASE": case}
  procs = [subprocess.Popen([sys.executable, str(script)], env={**env, "RANK": str(r)}, stdout=subprocess.PIPE,
                            text=True) for r in range(3)]
  outs = [p.communicate(timeout=120)[0] for p in procs]
  assert f"refused: sim rank 2 refused at the handshake: {named}" in outs[0], outs[0]
  assert all("refused" in out for out in outs), outs


def test_ctrl_c_stops_every_rank_and_saves(tmp_path):
  log_dir = tmp_path / "run"
  proc = subprocess.Popen([sys.executable, "-m", "disagg.cli", "train", *TOY, "--sims", "2", "--num-envs", "4",
                           "--iterations", "100000", "--log-dir", str(log_dir)],
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
  try:
    _wait_for_events(log_dir)
    time.sleep(2.0)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=90)
  finally:
    if proc.poll() is None:
      proc.kill()
  assert proc.returncode == 130, err[-2000:]
  assert torch.load(log_dir / "last.pt", weights_only=False)["iteration"] >= 1

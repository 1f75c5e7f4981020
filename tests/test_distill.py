"""`disagg distill`: a toy student learns its teacher's behaviour from images, the aux head learns the object
position, resume is exact, Ctrl-C saves, the grasp task distills locally and on 2 sims, bad input is refused."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from disagg.cli import main
from disagg.rl import Learner, LearnerCfg, ModelCfg, PPOCfg
from disagg.rl.distill import Distiller, DistillerCfg
from disagg.rl.student import Student, StudentCfg, load_student
from disagg.rl.teacher import load_teacher
from disagg.tasks.toy import TOY_MODEL, MemoryEnvs, PixelReachDistillEnvs

TOY = "Disagg-Toy-PixelReachDistill"
DEPTH, STEREO = "Disagg-Grasp-KukaAllegro-Depth", "Disagg-Grasp-KukaAllegro-StereoRGB"
BLIND_RETURN = -6.2
"""About the best return per PixelReach episode (8 steps) of a policy that does not see the target."""
TINY = ["--distill.student.encoder", "cnn", "--distill.student.model.actor-rnn-hidden", "16",
        "--distill.student.model.actor-rnn-layers", "1", "--distill.student.model.actor-mlp", "16",
        "--distill.student.model.conv-channels", "4", "8", "--distill.student.aux-mlp", "16",
        "--distill.schedule", "buffer", "--distill.num-minibatches", "1"]
"""A grasp student small enough for a CPU test (the buffer schedule: its one mini-batch is the cheapest)."""
TOY_STUDENT = {k: v for k, v in TOY_MODEL.items() if not k.startswith("critic_")}
"""The toys' network as a student's (it has no critic)."""


def scripted_teacher(path: Path, task: str = TOY, env=None) -> Path:
  """The optimal toy teacher, as a `disagg train` checkpoint: it reads the target vector (`object`) and
  points at it (mean = target), with a small fixed std."""
  model = ModelCfg(actor_rnn_hidden=0, actor_mlp=(), critic_rnn_hidden=0, critic_mlp=(8,), normalize_obs=False,
                   init_log_std=-2.0)
  cfg = LearnerCfg(ppo=PPOCfg(horizon=8, seq_len=8, num_minibatches=1), model=model,
                   actor_groups=("proprio", "object"), critic_groups=("proprio", "privileged"))
  learner = Learner(env or PixelReachDistillEnvs(4), cfg, "cpu", task=task)
  with torch.no_grad():
    learner.policy.mu.weight.copy_(torch.tensor([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]))
    learner.policy.mu.bias.zero_()
  learner.save(path)
  return path


@torch.no_grad()
def toy_return(policy, initial_state, episodes: int = 4, n: int = 64) -> float:
  """Mean episode return of a policy's action means on fresh toy envs."""
  env = PixelReachDistillEnvs(n, seed=123)
  obs, state, starts, total = env.reset(), initial_state(n), torch.ones(n, dtype=torch.bool), 0.0
  for _ in range(episodes * env.episode_length):
    mean, state, _ = policy.deploy_step(obs, state, starts)
    batch = env.step(mean.clamp(-1, 1))
    obs, starts, total = batch.obs, batch.done, total + float(batch.reward.sum())
  return total / (episodes * n)


def scalars(log_dir: Path, tag: str) -> list[float]:
  events = EventAccumulator(str(log_dir))
  events.Reload()
  return [e.value for e in events.Scalars(tag)]


def test_toy_student_reaches_its_teachers_return_and_learns_the_object_position(tmp_path):
  teacher = scripted_teacher(tmp_path / "teacher.pt")
  log_dir = tmp_path / "run"
  code = main(["distill", "--task", TOY, "--teacher", str(teacher), "--device", "cpu", "--num-envs", "32",
               "--iterations", "60", "--log-dir", str(log_dir), "--distill.learning-rate", "3e-3",
               "--distill.schedule", "buffer", "--distill.epochs", "2", "--distill.horizon", "8",
               "--distill.seq-len", "8",
               "--distill.warmup-iterations", "2", "--distill.mix-iterations", "4"])
  assert code == 0
  student = load_student(log_dir / "last.pt", "cpu")
  policy = load_teacher(teacher, "cpu").policy
  teacher_return = toy_return(policy, lambda n: policy.actor_core.initial_state(n, "cpu"))
  student_return = toy_return(student, lambda n: student.initial_state(n, "cpu"))
  print(f"toy returns per episode: teacher {teacher_return:.3f}, student {student_return:.3f}, blind ~{BLIND_RETURN}")
  assert teacher_return > -0.05  # the scripted teacher is optimal (return 0)
  assert student_return > teacher_return - 1.0  # an image-blind policy scores about -6.2
  error = scalars(log_dir, "distill/object_pos_error_cm")
  print(f"toy aux error: {error[0]:.1f} cm at the first rollout, {error[-1]:.1f} cm at the last")
  assert sum(error[-5:]) / 5 < 0.3 * error[0]
  prob = scalars(log_dir, "distill/teacher_prob")
  assert prob[:2] == [1.0, 1.0] and prob[2] == pytest.approx(0.8) and prob[6:] == [0.0] * 54
  assert scalars(log_dir, "distill/episodes_teacher")[0] == 32  # the warm-up: the teacher drove every episode
  for tag in ("distill/action_loss", "distill/aux_loss", "perf/env_steps"):
    assert len(scalars(log_dir, tag)) == 60, tag
  assert len(scalars(log_dir, "distill/return_student")) == 58  # none in the warm-up
  state = torch.load(log_dir / "last.pt", weights_only=False)
  assert state["kind"] == "student" and state["groups"]["actor"] == ("proprio", "stereo_rgb")
  assert set(state["carry"]["obs"]) >= {"object", "stereo_rgb", "object_pos"}


def _distiller(teacher: Path, seed: int = 7) -> Distiller:
  cfg = DistillerCfg(student=StudentCfg(encoder="cnn", model=ModelCfg(**TOY_STUDENT), aux_mlp=(16,)), schedule="buffer",
                     horizon=8, seq_len=4, num_minibatches=2, learning_rate=1e-3, warmup_iterations=1, mix_iterations=2)
  return Distiller(PixelReachDistillEnvs(16, seed=3), cfg, load_teacher(teacher, "cpu"), "cpu", TOY, seed=seed)


def test_resume_is_bitwise_identical_to_an_uninterrupted_run(tmp_path):
  teacher = scripted_teacher(tmp_path / "teacher.pt")
  straight = _distiller(teacher)
  for _ in range(4):
    straight.iterate()
  first = _distiller(teacher)
  for _ in range(2):
    first.iterate()
  first.save(tmp_path / "ckpt.pt")
  first.iterate()  # wander off: the resumed run must not depend on anything left in memory
  resumed = _distiller(teacher, seed=99)
  resumed.load(tmp_path / "ckpt.pt")
  assert resumed.iteration == 2
  for _ in range(2):
    resumed.iterate()
  for (name, a), b in zip(straight.student.state_dict().items(), resumed.student.state_dict().values()):
    assert torch.equal(a, b), name
  other = Distiller(PixelReachDistillEnvs(16, seed=3), DistillerCfg(student=straight.cfg.student),
                    load_teacher(teacher, "cpu"), "cpu", TOY)
  with pytest.raises(ValueError, match="trained with --distill.schedule buffer; this run has --distill.schedule step"):
    other.load(tmp_path / "ckpt.pt")  # the default changed: a resume never switches the schedule silently


def test_ctrl_c_saves_a_student_checkpoint_that_resumes(tmp_path, ctrl_c_then_resume):
  teacher, log_dir = scripted_teacher(tmp_path / "teacher.pt"), tmp_path / "interrupted"
  cmd = [sys.executable, "-m", "disagg.cli", "distill", "--task", TOY, "--teacher", str(teacher), "--device", "cpu",
         "--num-envs", "8", "--iterations", "100000", "--log-dir", str(log_dir), "--distill.save-interval", "1",
         "--distill.schedule", "buffer", "--distill.num-minibatches", "1"]
  assert ctrl_c_then_resume(cmd, log_dir)["kind"] == "student"


def test_deploy_step_of_teacher_and_student(tmp_path):
  """The method export relies on: action mean, the actor's new LSTM state, and the object position."""
  env = PixelReachDistillEnvs(3)
  obs = env.reset()
  student = Student(env.spec, StudentCfg(encoder="cnn", model=ModelCfg(**TOY_STUDENT)), ("proprio", "stereo_rgb"), 3)
  mean, (h, c), extra = student.deploy_step(obs, student.initial_state(3, "cpu"), torch.ones(3, dtype=torch.bool))
  assert mean.shape == (3, 2) and h.shape == (1, 3, 64) and extra["object_pos"].shape == (3, 3)
  policy = load_teacher(scripted_teacher(tmp_path / "t.pt"), "cpu").policy
  mean, _, extra = policy.deploy_step(obs, policy.actor_core.initial_state(3, "cpu"), torch.ones(3, dtype=torch.bool))
  assert torch.allclose(mean, obs["object"]) and extra == {}
  sizes = {k: v for k, v in TOY_STUDENT.items() if k != "conv_channels"}
  resnet = Student(env.spec, StudentCfg(encoder="resnet18", model=ModelCfg(**sizes)), ("proprio", "stereo_rgb"), 3)
  left_only = {**obs, "stereo_rgb": obs["stereo_rgb"].clone()}
  left_only["stereo_rgb"][:, 1] = 0
  assert sum(p.numel() for p in resnet.encoders.parameters()) > 11_000_000  # one ResNet-18 for both views
  a = resnet.features(obs)
  b = resnet.features(left_only)
  e = resnet.cfg.model.embedding_dim
  assert torch.equal(a[:, :e], b[:, :e]) and not torch.equal(a[:, e:2 * e], b[:, e:2 * e])


def _refused(capsys, tmp_path, *flags: str, task: str = TOY) -> str:
  log_dir = tmp_path / "never"
  code = main(["distill", "--task", task, "--device", "cpu", "--num-envs", "4", "--iterations", "1",
               "--log-dir", str(log_dir), *flags])
  assert code == 2
  assert not log_dir.exists()
  return capsys.readouterr().err


def test_bad_input_is_refused_before_anything_is_written(tmp_path, capsys):
  junk = tmp_path / "junk.pt"
  junk.write_text("not a checkpoint")
  assert "--teacher: required" in _refused(capsys, tmp_path)
  err = _refused(capsys, tmp_path, "--teacher", str(junk))
  assert f"--teacher {junk}: not a checkpoint" in err
  other = tmp_path / "memory.pt"
  Learner(MemoryEnvs(4), LearnerCfg(model=ModelCfg(**TOY_MODEL), ppo=PPOCfg(num_minibatches=1)), "cpu",
          task="Disagg-Toy-Memory").save(other)
  err = _refused(capsys, tmp_path, "--teacher", str(other))
  assert "trained on task Disagg-Toy-Memory" in err
  state = torch.load(other, weights_only=False)
  state["task"] = None  # a checkpoint that does not name its task: its observation groups decide
  torch.save(state, other)
  err = _refused(capsys, tmp_path, "--teacher", str(other))
  assert "reads observation group 'proprio' as (2,) float32; --task Disagg-Toy-PixelReachDistill emits (1,)" in err
  teacher = scripted_teacher(tmp_path / "teacher.pt")
  err = _refused(capsys, tmp_path, "--teacher", str(teacher), "--distill.student.image-size", "80x60")
  assert "--distill.student.image-size 80x60: the cameras render 16x16" in err
  student = tmp_path / "student.pt"
  Distiller(PixelReachDistillEnvs(4), DistillerCfg(student=StudentCfg(encoder="cnn", model=ModelCfg(**TOY_STUDENT)),
                                                  schedule="buffer", num_minibatches=1),
            load_teacher(teacher, "cpu"), "cpu", TOY).save(student)
  err = _refused(capsys, tmp_path, "--teacher", str(student))
  assert "a student checkpoint" in err


@pytest.fixture(scope="module")
def depth_teacher(tmp_path_factory):
  """A depth teacher of one tiny PPO iteration (its quality does not matter to these runs)."""
  log_dir = tmp_path_factory.mktemp("depth_teacher")
  code = main(["train", "--task", DEPTH, "--num-envs", "2", "--iterations", "1", "--resolution", "80x60",
               "--device", "cpu", "--log-dir", str(log_dir), "--learner.ppo.epochs", "1",
               "--learner.ppo.num-minibatches", "1", "--learner.model.actor-rnn-hidden", "16",
               "--learner.model.critic-rnn-hidden", "16", "--learner.model.actor-mlp", "16",
               "--learner.model.critic-mlp", "16", "--learner.model.conv-channels", "4", "8"])
  assert code == 0
  return log_dir / "last.pt"


SHORT = ["--env.episode-length-s", "0.2", "--distill.teacher-floor", "0.5"]
"""12-step episodes, half of them driven by the teacher: both success rates get logged in 2 iterations."""


def test_grasp_distillation_runs_locally_with_both_success_rates(tmp_path, depth_teacher):
  log_dir = tmp_path / "local"
  code = main(["distill", "--task", STEREO, "--teacher", str(depth_teacher), "--num-envs", "2", "--iterations", "2",
               "--resolution", "80x60", "--device", "cpu", "--log-dir", str(log_dir), *TINY, *SHORT])
  assert code == 0
  for tag in ("distill/action_loss", "distill/aux_loss", "distill/object_pos_error_cm", "reward_terms/reach"):
    assert len(scalars(log_dir, tag)) == 2, tag
  for tag in ("success/student", "success/teacher"):  # logged in the iterations where such episodes ended
    assert len(scalars(log_dir, tag)) >= 1, tag
  state = torch.load(log_dir / "last.pt", weights_only=False)
  assert state["groups"]["actor"] == ("proprio", "stereo_rgb") and state["teacher"]["task"] == DEPTH
  student = load_student(log_dir / "last.pt", "cpu")
  assert student.encoders["stereo_rgb"].shape == (3, 60, 80)  # one view: the pair shares the encoder
  summary = json.loads((log_dir / "summary.json").read_text())
  assert summary["iterations"] == 2 and 0.0 <= summary["success_student"] <= 1.0
  # The student, as deployed, drives `disagg eval` (and play) on the stereo task alone: no depth rendered.
  out = tmp_path / "eval"
  assert main(["eval", "--task", STEREO, "--checkpoint", str(log_dir / "last.pt"), "--resolution", "80x60",
               "--num-envs", "2", "--episodes", "2", "--device", "cpu", "--env.episode-length-s", "0.2",
               "--out", str(out)]) == 0
  results = json.loads((out / "results.json").read_text())
  assert results["source"].startswith("student") and results["episodes"] == 2


def test_the_state_teacher_baseline_is_one_flag_apart(tmp_path):
  """A State-task teacher: the student's envs then render the teacher's noisy object view, not depth."""
  teacher_dir, log_dir = tmp_path / "state_teacher", tmp_path / "student"
  assert main(["train", "--task", "Disagg-Grasp-KukaAllegro-State", "--num-envs", "2", "--iterations", "1",
               "--device", "cpu", "--log-dir", str(teacher_dir), "--learner.ppo.epochs", "1",
               "--learner.ppo.num-minibatches", "1", "--learner.model.actor-rnn-hidden", "0",
               "--learner.model.critic-rnn-hidden", "0", "--learner.model.actor-mlp", "16",
               "--learner.model.critic-mlp", "16"]) == 0
  code = main(["distill", "--task", STEREO, "--teacher", str(teacher_dir / "last.pt"), "--num-envs", "2",
               "--iterations", "1", "--resolution", "80x60", "--device", "cpu", "--log-dir", str(log_dir),
               "--distill.horizon", "4", "--distill.seq-len", "4", *TINY])
  assert code == 0
  state = torch.load(log_dir / "last.pt", weights_only=False)
  names = [o["name"] for o in state["spec"]["obs"]]
  assert "object" in names and "depth" not in names and state["teacher"]["groups"] == ("proprio", "object")


def test_grasp_distillation_on_two_simulators(tmp_path, depth_teacher):
  log_dir = tmp_path / "sims"
  run = subprocess.run([sys.executable, "-m", "disagg.cli", "distill", "--task", STEREO, "--teacher", str(depth_teacher),
                        "--sims", "2", "--num-envs", "2", "--iterations", "2", "--resolution", "80x60", "--device",
                        "cpu", "--log-dir", str(log_dir), "--distill.horizon", "4", "--distill.seq-len", "4", *TINY],
                       capture_output=True, text=True, timeout=600)
  assert run.returncode == 0, run.stderr[-3000:]
  assert "rank   2  sim" in run.stdout
  state = torch.load(log_dir / "last.pt", weights_only=False)
  assert state["iteration"] == 2 and state["spec"]["num_envs"] == 4 and state["kind"] == "student"
  names = [o["name"] for o in state["spec"]["obs"]]
  assert {"depth", "stereo_rgb", "object_pos"} <= set(names)


def test_data_parallel_distillation_on_the_toy(tmp_path):
  """--learners 2: two colocated learners, each with its own envs, gradients and statistics all-reduced."""
  teacher = scripted_teacher(tmp_path / "teacher.pt")
  log_dir = tmp_path / "dp"
  run = subprocess.run([sys.executable, "-m", "disagg.cli", "distill", "--task", TOY, "--teacher", str(teacher),
                        "--device", "cpu", "--learners", "2", "--num-envs", "8", "--iterations", "2", "--log-dir",
                        str(log_dir), "--distill.schedule", "buffer", "--distill.horizon", "8", "--distill.seq-len", "8"],
                       capture_output=True, text=True, timeout=600)
  assert run.returncode == 0, run.stderr[-3000:]
  assert scalars(log_dir, "perf/env_steps") == [128.0, 256.0]  # 8 steps x 16 envs of both learners
  assert scalars(log_dir, "distill/episodes_student") == [16.0, 16.0]  # both learners' episodes counted
  assert torch.load(log_dir / "last.pt", weights_only=False)["iteration"] == 2

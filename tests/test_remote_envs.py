"""Simulator ranks over the wire (gloo, CPU): every StepBatch field reaches the learner, and any mjlab task
runs as a sim rank."""

import subprocess
import sys
import textwrap

import torch

from disagg.eval.logs import read_scalars


FIELDS = textwrap.dedent("""
  import datetime, os, sys, torch, torch.distributed as dist
  sys.path.insert(0, os.environ["TESTS"])
  from test_learner import ScriptedEnvs
  from disagg.runtime.remote import RemoteEnvs
  from disagg.runtime.sim_worker import run_sim
  rank = int(os.environ["RANK"])
  dist.init_process_group("gloo", rank=rank, world_size=2, timeout=datetime.timedelta(seconds=60))
  if rank == 1:
    run_sim([ScriptedEnvs(4, num_objects=3)], 0, "cpu")
  else:
    envs, local = RemoteEnvs((1,), "cpu", "cpu", 60.0), ScriptedEnvs(4, num_objects=3)
    assert envs.spec.num_objects == 3 and envs.spec.reward_terms == ("reach", "lift")
    assert torch.equal(envs.reset()["proprio"].reshape(4, 3), local.reset()["proprio"])
    for _ in range(6):
      actions = torch.randn(4, 2)
      got, want = envs.step(actions), local.step(actions)
      for name in ("reward", "terminated", "truncated", "episode_return", "episode_length", "episode_success",
                   "success", "episode_time_to_success", "object_index"):
        assert torch.equal(getattr(got, name), getattr(want, name)), name
      assert all(torch.equal(got.reward_terms[k], want.reward_terms[k]) for k in want.reward_terms)
    envs.close()
    print("every field arrived")
  dist.destroy_process_group()
""")


def test_success_time_to_success_and_object_index_cross_the_wire(run_ranks):
  outs, codes = run_ranks(FIELDS)
  assert "every field arrived" in outs[0][0], outs[0][1][-3000:]
  assert codes == [0, 0], [err[-2000:] for _, err in outs]


def test_an_mjlab_task_trains_on_two_simulator_ranks(tmp_path):
  """Mjlab-Cartpole-Swingup through the local launcher: its reward terms reach the logs, and, since it
  reports no success flag, the wire says so (no success/instant of zeros)."""
  quick = ["--learner.model.actor-rnn-hidden", "16", "--learner.model.critic-rnn-hidden", "16",
           "--learner.ppo.horizon", "8", "--learner.ppo.seq-len", "8", "--learner.ppo.epochs", "1",
           "--learner.ppo.num-minibatches", "1"]
  run = subprocess.run([sys.executable, "-m", "disagg.cli", "train", "--task", "Mjlab-Cartpole-Swingup", "--sims", "2",
                        "--num-envs", "2", "--iterations", "2", "--device", "cpu", "--log-dir", str(tmp_path), *quick],
                       capture_output=True, text=True, timeout=300)
  assert run.returncode == 0, run.stderr[-3000:]
  state = torch.load(tmp_path / "last.pt", weights_only=False)
  assert state["iteration"] == 2 and state["spec"]["num_envs"] == 4
  scalars = read_scalars(tmp_path)
  for term in state["spec"]["reward_terms"]:
    assert [step for step, _ in scalars[f"reward_terms/{term}"]] == [1, 2], term
  assert any(value != 0 for _, value in scalars[f"reward_terms/{state['spec']['reward_terms'][0]}"])
  assert "success/instant" not in scalars

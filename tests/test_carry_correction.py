"""The carry correction (benchmarks/carry_correction.py): the carry expert's labels, the edge-aware loss, and a
run on the example policy that writes a checkpoint with only the actor's MLP changed, which `disagg eval` reads."""

from pathlib import Path

import pytest
import torch

from disagg.tasks.grasp.carry_expert import carry_label

POLICY = Path(__file__).parents[1] / "examples" / "policies" / "grasp_state_cpu.pt"
LO, HI = torch.tensor([0.25, -0.35, 0.28]), torch.tensor([0.75, 0.35, 0.90])


@pytest.fixture(scope="module")
def correction(load_benchmark):
  return load_benchmark("carry_correction")


def test_the_expert_keeps_the_policy_until_the_lift_then_carries_with_the_latched_grip():
  mean = torch.tensor([[1.3, 0.1, 0.7, 0.9, 0.5, 0.2, 1.4, 1.9, -1.5, -0.1, -1.6]]).repeat(3, 1)
  lifted = torch.tensor([False, True, True])
  grip = torch.full((3, 8), 0.25)
  tracked = torch.tensor([[0.70, 0.10, 0.80], [0.70, 0.10, 0.80], [0.74, 0.30, 0.80]])
  palm = torch.tensor([[0.72, 0.11, 0.66], [0.72, 0.11, 0.66], [0.72, 0.11, 0.66]])
  to_goal = torch.tensor([[-0.2, -0.1, 0.06], [-0.2, -0.1, 0.06], [0.4, 0.4, 0.5]])
  out = carry_label(mean, lifted, grip, tracked, palm, to_goal, LO, HI, gain=0.5)
  assert torch.equal(out[0], mean[0].clamp(-1, 1))  # not lifted: the policy's own, as the env clips it
  # lifted: x, y from the tracked palm plus gain x the offset (0.60 m, 0.05 m), z from the actual palm plus the
  # whole height offset (0.72 m), in the box's units; the rest the latched grip
  want = torch.tensor([(0.60 - 0.25) / 0.25 - 1, 0.05 / 0.35, (0.72 - 0.28) / 0.31 - 1])
  assert torch.allclose(out[1, :3], want, atol=1e-6)
  assert torch.equal(out[1, 3:], grip[1])
  assert torch.equal(out[2, :3], torch.ones(3))  # beyond the box: its edge


def test_the_loss_ignores_means_beyond_an_edge_label_only_on_that_side(correction):
  label = torch.tensor([[1.0, -1.0, 0.5, 1.0]])
  mean = torch.tensor([[1.7, -1.2, 0.7, 0.6]])
  # 1.7 and -1.2 clip to their labels' edges: no error; 0.2 and 0.4 off: (0.04 + 0.16) / 4
  assert correction.edge_aware_mse(mean, label).item() == pytest.approx(0.05)


@pytest.mark.parametrize("bad", [["--rounds", "-1"], ["--num-envs", "0"], ["--expert-share", "1.5"],
                                 ["--noisy-share", "-0.1"], ["--gain", "0"], ["--lift-m", "-1"],
                                 ["--noise-scale", "-1"], ["--adr", "2"], ["--objects", "0"]])
def test_bad_values_are_refused_by_name(correction, bad, capsys):
  with pytest.raises(SystemExit):
    correction.parse_args(["--checkpoint", str(POLICY), *bad])
  assert bad[0] in capsys.readouterr().err


def test_a_round_on_the_example_policy_carries_with_the_expert_and_changes_only_the_actor(correction, tmp_path):
  """Two worlds, one fit: the expert carries the example's own lift to the goal (whether the grip then holds
  for the 2 s is a knife edge at level 0: docs/benchmarks.md); the written checkpoint differs from the input
  only in the actor's MLP and mean head, records its rounds, and loads as eval loads a policy."""
  from disagg.rl.export import load_exportable
  from disagg.rl.learner import read_checkpoint_file

  args = correction.parse_args(["--checkpoint", str(POLICY), "--out", str(tmp_path), "--rounds", "1",
                                "--num-envs", "2", "--noisy-share", "0", "--fit-steps", "5", "--batch-size", "64"])
  rows = correction.run(args)
  assert [r["fits"] for r in rows] == [0, 1] and rows[0]["closest_m"] < 0.1, rows  # the expert carried it there
  assert rows[1]["expert_share"] == 0.5 and rows[1]["samples"] == 2 * rows[0]["samples"]
  before, after = read_checkpoint_file(POLICY, "--checkpoint"), read_checkpoint_file(tmp_path / "last.pt", "x")
  changed = {k for k in before["policy"] if not torch.equal(before["policy"][k], after["policy"][k])}
  assert changed and all(k.startswith(correction.FITTED) for k in changed), changed
  assert after["carry_correction"]["rounds"] == rows and (tmp_path / "round_1.pt").exists()
  history = after["carry_correction"]["previous"]  # the example's own corrections (classic, Warp), then none more
  assert [h["settings"]["backend"] for h in history] == ["mujoco", "warp"], history
  assert history[-1]["rounds"] == before["carry_correction"]["rounds"] and "previous" not in history[-1]
  assert "| 1 | 1 |" in (tmp_path / "rounds.md").read_text()
  item = load_exportable(tmp_path / "last.pt")  # what eval's loader reads
  assert item.model.actor_groups == ("proprio", "object") and item.spec.action_dim == 11


def test_on_mujoco_warp_the_expert_carries_the_example_policys_lift_to_the_goal(correction, tmp_path):
  """--backend warp, the path the example policy's second fit ran: one rollout (no fit) on MuJoCo Warp with the
  expert driving both worlds brings the object within 0.1 m of the goal (the 2 s hold after it is a knife edge
  at level 0) and writes a checkpoint. The example policy carries by itself too, so this shows the Warp path
  runs and the expert's carry is sound there; the expert's own logic is the fake env's test below."""
  args = correction.parse_args(["--checkpoint", str(POLICY), "--out", str(tmp_path), "--rounds", "0",
                                "--num-envs", "2", "--noisy-share", "0", "--backend", "warp"])
  rows = correction.run(args)
  assert len(rows) == 1 and rows[0]["expert"].endswith("/2") and rows[0]["closest_m"] < 0.1, rows
  assert (tmp_path / "last.pt").exists() and not (tmp_path / "round_1.pt").exists()


class _FakeEnv:
  """What the carry expert reads of an env: one world, its object's height set by the test."""

  def __init__(self) -> None:
    from types import SimpleNamespace as NS

    self.device, self.num_envs = "cpu", 1
    self.obj = NS(data=NS(root_link_pos_w=torch.tensor([[0.7, 0.1, 0.30]])))
    palm = torch.tensor([[0.7, 0.1, 0.40]])
    term = NS(cfg=NS(palm=NS(pos_lo=tuple(LO.tolist()), pos_hi=tuple(HI.tolist()))), action_dim=11,
              tracked_pose=(palm, None), frame_position=palm)
    self.action_manager = NS(get_term=lambda name: term)
    self.scene = type("Scene", (dict,), {"env_origins": torch.zeros(1, 3)})(object=self.obj)

  def lift_to(self, z: float) -> None:
    self.obj.data.root_link_pos_w = torch.tensor([[0.7, 0.1, z]])


def test_the_expert_latches_the_grip_at_the_lift_lets_go_on_a_drop_and_settles_again_after_a_reset():
  from disagg.tasks.grasp.carry_expert import CarryExpert

  env = _FakeEnv()
  expert = CarryExpert(env, (0.5, 0.0, 0.75), gain=0.2, lift_m=0.15, settle_steps=2)
  mean = lambda v: torch.full((1, 11), v)  # noqa: E731
  expert.reset()
  for z in (0.30, 0.28):  # settling: rest 0.28; even a high object is not carried yet
    assert torch.equal(expert(mean(0.1)), mean(0.1))
    expert.observe(torch.tensor([False]))
  env.lift_to(0.50)  # lifted: the grip of this step's mean, kept while lifted whatever the mean does
  assert torch.equal(expert(mean(0.3))[0, 3:], torch.full((8,), 0.3))
  expert.observe(torch.tensor([False]))
  assert torch.equal(expert(mean(-0.9))[0, 3:], torch.full((8,), 0.3))
  expert.observe(torch.tensor([False]))
  env.lift_to(0.35)  # dropped below the lift: the policy's own again
  assert torch.equal(expert(mean(-0.9)), mean(-0.9))
  expert.observe(torch.tensor([True]))  # a new episode settles afresh: a high object is not carried at once
  env.lift_to(0.60)
  assert torch.equal(expert(mean(0.5)), mean(0.5))


def test_the_loss_weighs_each_sample(correction):
  label = torch.zeros(2, 2)
  mean = torch.tensor([[1.0, 1.0], [2.0, 0.0]])  # errors 1 + 1 and 4 + 0
  assert correction.edge_aware_mse(mean, label, torch.tensor([1.0, 1.0])).item() == pytest.approx(1.5)
  assert correction.edge_aware_mse(mean, label, torch.tensor([3.0, 1.0])).item() == pytest.approx((6 + 4) / 8)

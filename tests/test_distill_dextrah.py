"""DextrAH-RGB's distillation pieces: its stereo student (default, with local pretrained weights), its loss,
its per-step update schedule, its image augmentation (training only), and the student's flags honoured or
refused by name."""

import math
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from disagg.envs.spec import EnvSpec, ObsSpec
from disagg.rl import ModelCfg
from disagg.rl.augment import AugmentCfg, Augmenter
from disagg.rl.distill import Distiller, DistillerCfg, action_terms
from disagg.rl.stereo_encoder import ResNet18, StereoEncoder
from disagg.rl.student import Student, StudentCfg
from disagg.rl.teacher import load_teacher
from disagg.tasks.toy import PixelReachDistillEnvs

from test_distill import TOY, TOY_STUDENT, scripted_teacher

SMALL = ModelCfg(actor_rnn_hidden=16, actor_rnn_layers=1, actor_mlp=(16,))
"""LSTM and MLP sizes small enough that the dextrah student's ResNet dominates a CPU test."""


def pair_spec(n: int, height: int = 32, width: int = 48) -> EnvSpec:
  return EnvSpec(obs=(ObsSpec("proprio", (5,), "float32"), ObsSpec("stereo_rgb", (2, 3, height, width), "uint8"),
                      ObsSpec("depth", (1, height, width), "uint16"), ObsSpec("object_pos", (3,), "float32")),
                 action_dim=4, num_envs=n, episode_length=8)


def pair_obs(n: int, seed: int = 0) -> dict[str, torch.Tensor]:
  g = torch.Generator().manual_seed(seed)
  return {"proprio": torch.randn(n, 5, generator=g),
          "stereo_rgb": torch.randint(0, 256, (n, 2, 3, 32, 48), generator=g).to(torch.uint8)}


@pytest.fixture(scope="module")
def teacher(tmp_path_factory):
  return load_teacher(scripted_teacher(tmp_path_factory.mktemp("teacher") / "teacher.pt"), "cpu")


def test_the_default_student_is_dextrah_rgbs_and_its_pair_embedding_reads_both_views():
  cfg = StudentCfg(model=SMALL, aux_mlp=(16,))
  default = StudentCfg().model
  assert cfg.encoder == "dextrah" and (default.actor_rnn_hidden, default.actor_rnn_layers) == (512, 1)
  student = Student(pair_spec(3), cfg, ("proprio", "stereo_rgb"), 3).eval()
  encoder = student.encoders["stereo_rgb"]
  assert isinstance(encoder, StereoEncoder) and student.rnn_norm is not None
  assert sum(p.numel() for p in encoder.resnet18.parameters()) == 11_176_512  # torchvision's resnet18 minus fc
  obs = pair_obs(3)
  x = student.features(obs)
  assert x.shape == (3, 64 + 5)  # one 64-d embedding of the pair, then proprio
  swapped = {**obs, "stereo_rgb": obs["stereo_rgb"].flip(1)}
  assert not torch.allclose(student.features(swapped)[:, :64], x[:, :64])  # the views are told apart
  right = {**obs, "stereo_rgb": obs["stereo_rgb"].clone()}
  right["stereo_rgb"][:, 1] = 0
  assert not torch.allclose(student.features(right)[:, :64], x[:, :64])  # the right view is read
  mean, state, extra = student.deploy_step(obs, student.initial_state(3, "cpu"), torch.ones(3, dtype=torch.bool))
  assert mean.shape == (3, 4) and state[0].shape == (1, 3, 16) and extra["object_pos"].shape == (3, 3)
  # DEXTRAH's wiring: the MLP reads [LayerNorm(LSTM out), x], the aux head [MLP out, x]
  assert student.actor_mlp[0].in_features == 16 + 69 and student.aux[0][0].in_features == 16 + 69


def test_frozen_backbone_gets_no_gradient_and_the_rest_does():
  student = Student(pair_spec(2), StudentCfg(model=SMALL, aux_mlp=(16,)), ("proprio", "stereo_rgb"), 3)
  student.set_backbone_training(False)
  mean, _, _ = student.deploy_step(pair_obs(2), student.initial_state(2, "cpu"), torch.ones(2, dtype=torch.bool))
  mean.sum().backward()
  encoder = student.encoders["stereo_rgb"]
  assert all(p.grad is None for p in encoder.resnet18.parameters())
  assert encoder.downproject[0].weight.grad is not None and encoder.embd_token.grad is not None


def test_pretrained_loads_a_local_torchvision_state_dict_and_refuses_others(tmp_path, teacher):
  torch.manual_seed(5)
  source = ResNet18()
  with torch.no_grad():
    for t in source.state_dict().values():
      if t.is_floating_point():
        t.copy_(torch.randn_like(t))
  path = tmp_path / "resnet18.pth"
  torch.save({**source.state_dict(), "fc.weight": torch.zeros(1000, 512), "fc.bias": torch.zeros(1000)}, path)
  cfg = DistillerCfg(student=StudentCfg(model=SMALL, aux_mlp=(16,), pretrained=path), schedule="buffer",
                     num_minibatches=1, horizon=2, seq_len=2)
  distiller = Distiller(PixelReachDistillEnvs(2), cfg, teacher, "cpu", TOY)
  loaded = distiller.student.encoders["stereo_rgb"].resnet18.state_dict()
  for k, v in source.state_dict().items():
    assert torch.equal(loaded[k], v), k
  assert "layer2.0.downsample.1.running_var" in loaded and "bn1.num_batches_tracked" in loaded
  bad = tmp_path / "other.pth"
  torch.save({"conv1.weight": torch.zeros(64, 3, 7, 7)}, bad)
  with pytest.raises(ValueError, match=r"--distill.student.pretrained .*other.pth: not a torchvision ResNet-18"):
    Distiller(PixelReachDistillEnvs(2), replace(cfg, student=replace(cfg.student, pretrained=bad)), teacher, "cpu", TOY)
  with pytest.raises(ValueError, match=r"--distill.student.pretrained .*: no such file"):
    StudentCfg(pretrained=tmp_path / "missing.pth")
  with pytest.raises(ValueError, match=r"--distill.student.encoder cnn has none to load"):
    StudentCfg(encoder="cnn", pretrained=path)


def test_dextrah_loss_is_its_precision_weighted_norms():
  g = torch.Generator().manual_seed(0)
  mean, teacher_mean = torch.randn(6, 4, generator=g), torch.randn(6, 4, generator=g)
  log_std, teacher_log_std = torch.randn(4, generator=g) * 0.3, (torch.randn(4, generator=g) * 0.3).expand(6, 4)
  m, s = action_terms(DistillerCfg(), mean, log_std, teacher_mean, teacher_log_std)
  sigma_t = teacher_log_std.exp()
  # DEXTRAH: weighted_l2(mu_s, mu_t, 1 / sigma_t^2) and l2(sigma_s, sigma_t), per env, then the mean over envs
  want_m = sum(math.sqrt(sum(float((mean[i, a] - teacher_mean[i, a]) ** 2 / sigma_t[i, a] ** 2) for a in range(4)))
               for i in range(6)) / 6
  want_s = (log_std.exp() - sigma_t).norm(dim=-1).mean()
  assert m.item() == pytest.approx(float(want_m), rel=1e-5) and s.item() == pytest.approx(float(want_s), rel=1e-5)
  m, s = action_terms(DistillerCfg(loss="squared"), mean, log_std, teacher_mean, teacher_log_std)
  assert m.item() == pytest.approx(float((mean - teacher_mean).square().mean()), rel=1e-6)
  assert s.item() == pytest.approx(float((log_std - teacher_log_std).square().mean()), rel=1e-6)
  with pytest.raises(ValueError, match="--distill.precision-weighted True: applies to --distill.loss squared"):
    DistillerCfg(precision_weighted=True)


def test_step_schedule_takes_an_adam_step_every_env_step_without_a_buffer(teacher):
  cfg = DistillerCfg(student=StudentCfg(encoder="cnn", model=ModelCfg(**TOY_STUDENT), aux_mlp=(16,)),
                     schedule="step", horizon=4)
  distiller = Distiller(PixelReachDistillEnvs(4), cfg, teacher, "cpu", TOY)
  assert distiller.storage is None
  stats = distiller.iterate()
  steps = {s["step"].item() for s in distiller.optimizer.state.values()}
  assert steps == {4.0} and stats["distill/action_loss"] > 0
  assert all(not s.requires_grad for s in distiller.state)  # 1-step BPTT: the carried state is detached
  with pytest.raises(ValueError, match="--distill.seq-len 4: only the buffer schedule replays a rollout"):
    DistillerCfg(schedule="step", seq_len=4)


def test_augmentation_is_seeded_per_env_and_drawn_at_episode_starts():
  spec = pair_spec(4)
  rgb = torch.randint(30, 220, (4, 2, 3, 32, 48), generator=torch.Generator().manual_seed(1)).to(torch.uint8)
  frames = {"stereo_rgb": rgb,
            "depth": torch.full((4, 1, 32, 48), 800, dtype=torch.uint16)}
  groups = ("proprio", "stereo_rgb", "depth")
  cfg = AugmentCfg(blur_prob=0.0, stick_prob=0.01)
  a, b = Augmenter(cfg, spec, groups, "cpu", seed=3), Augmenter(cfg, spec, groups, "cpu", seed=3)
  starts = torch.ones(4, dtype=torch.bool)
  a.reset(starts)
  b.reset(starts)
  out_a, out_b = a(frames), b(frames)
  assert torch.equal(out_a["stereo_rgb"], out_b["stereo_rgb"]) and torch.equal(out_a["depth"], out_b["depth"])
  assert out_a["stereo_rgb"].dtype == torch.uint8 and out_a["depth"].dtype == torch.uint16
  changed = (out_a["stereo_rgb"].float() - frames["stereo_rgb"].float()).abs().mean(dim=(1, 2, 3, 4))
  assert (changed > 1).all()  # every env jittered (color_prob 1)
  assert not torch.equal(out_a["stereo_rgb"][0], out_a["stereo_rgb"][1])  # each env its own parameters
  depth_changed = (out_a["depth"] != frames["depth"]).float().mean()
  assert 0 < depth_changed < 0.5  # noise on some pixels, the scene kept
  color = a.color.clone()
  a.reset(torch.tensor([False, True, False, False]))
  assert torch.equal(a.color[[0, 2, 3]], color[[0, 2, 3]]) and not torch.equal(a.color[1], color[1])
  blur = Augmenter(AugmentCfg(color_prob=0.0, blur_prob=1.0, depth=False), spec, groups, "cpu", seed=3)
  blur.reset(starts)
  assert not torch.equal(blur(frames)["stereo_rgb"], frames["stereo_rgb"])
  off = Augmenter(AugmentCfg(rgb=False, depth=False), spec, groups, "cpu", seed=3)
  assert not off.active


def test_the_student_sees_augmented_frames_in_training_only(teacher):
  cfg = DistillerCfg(student=StudentCfg(encoder="cnn", model=ModelCfg(**TOY_STUDENT), aux_mlp=(16,)), schedule="buffer",
                     horizon=2, seq_len=2, num_minibatches=1)
  distiller = Distiller(PixelReachDistillEnvs(4, seed=2), cfg, teacher, "cpu", TOY)
  first = distiller.obs["stereo_rgb"].clone()
  distiller.rollout()
  stored = distiller.storage.obs["stereo_rgb"][0].reshape(first.shape)
  assert not torch.equal(stored, first)  # trained on augmented frames
  recorded = distiller.recorded["obs"]["stereo_rgb"][0]
  assert torch.equal(recorded, first[:2])  # the export check gets them as rendered, as deployment does


def test_every_unused_student_field_is_refused_by_name():
  with pytest.raises(ValueError, match="--distill.student.model.critic-rnn-hidden 64: the student"):
    StudentCfg(model=ModelCfg(critic_rnn_hidden=64))
  with pytest.raises(ValueError, match=r"--distill.student.model.conv-channels \(8, 16\): .*encoder resnet18"):
    StudentCfg(encoder="resnet18", model=ModelCfg(conv_channels=(8, 16)))
  with pytest.raises(ValueError, match="--distill.student.model.embedding-dim 16: .*encoder dextrah"):
    StudentCfg(model=ModelCfg(embedding_dim=16))
  with pytest.raises(ValueError, match="--distill.student.model.obs-norm-schedule rollout"):
    StudentCfg(model=ModelCfg(obs_norm_schedule="rollout"))
  with pytest.raises(ValueError, match="--distill.student.model.depth-near-mm 400.0"):
    StudentCfg(model=ModelCfg(depth_near_mm=400.0))
  StudentCfg(encoder="cnn", model=ModelCfg(conv_channels=(8, 16), depth_near_mm=400.0))  # the CNN reads both


def test_obs_norm_warm_start_is_honoured(teacher):
  for warm in (False, True):
    model = ModelCfg(**TOY_STUDENT, obs_norm_warm_start=warm)
    cfg = DistillerCfg(student=StudentCfg(encoder="cnn", model=model, aux_mlp=(16,)), schedule="buffer",
                       horizon=2, seq_len=2, num_minibatches=1)
    distiller = Distiller(PixelReachDistillEnvs(4), cfg, teacher, "cpu", TOY)
    assert distiller.student.norms["proprio"].count.item() == (4.0 if warm else 0.0)


def test_a_bf16_student_exports_in_float32_checked_on_its_recorded_rollout(tmp_path, teacher):
  from disagg.rl.export import export, runner
  from disagg.rl.student import load_student

  model = ModelCfg(**TOY_STUDENT, bf16_encoder=True)
  cfg = DistillerCfg(student=StudentCfg(encoder="cnn", model=model, aux_mlp=(16,)), schedule="buffer",
                     horizon=8, seq_len=8, num_minibatches=1)
  distiller = Distiller(PixelReachDistillEnvs(4, seed=1), cfg, teacher, "cpu", TOY)
  distiller.iterate()
  distiller.save(tmp_path / "student.pt")
  info = export(tmp_path / "student.pt", "torchscript", tmp_path / "out")
  recorded = info["check"]["recorded"]
  assert recorded["steps"] == 8 and recorded["envs"] == 2 and max(recorded["max_abs_diff"].values()) < 1e-4
  run = runner(tmp_path / "out" / "actor.pt", "torchscript", [o["name"] for o in info["outputs"]])
  obs = {g: x[0] for g, x in distiller.recorded["obs"].items()}
  state = load_student(tmp_path / "student.pt", "cpu").initial_state(2, "cpu")
  got = run({**obs, "h": state[0], "c": state[1]})["action"]
  starts = torch.ones(2, dtype=torch.bool)
  f32 = load_student(tmp_path / "student.pt", "cpu", float32=True).deploy_step(obs, state, starts)[0]
  bf16 = load_student(tmp_path / "student.pt", "cpu").deploy_step(obs, state, starts)[0]
  assert (got - f32).abs().max() < 1e-4 < (got - bf16).abs().max()  # float32, not the bf16 model

"""The distilled student: each view of a stereo pair through one shared encoder, fused with proprio, an
LSTM, an MLP, a Gaussian head and an auxiliary head that predicts the object's position.

    left, right --(shared CNN or ResNet-18)--> e_l, e_r;  [e_l, e_r, norm(proprio)] -> LSTM -> h
    h -> MLP -> mu (Gaussian with a learned state-independent log-std);  h -> aux MLP -> object position

Sizes come from `ModelCfg`'s actor fields (default: the paper's depth model: conv [16, 32, 64, 128],
32-d embedding per view, a 2 x 1024 LSTM, MLP [512, 512, 256]). `encoder="resnet18"` replaces the small CNN
by a ResNet-18 per view (random init). It is written here, not taken from torchvision, whose compiled
operators do not load with this torch; its normalization is GroupNorm, not BatchNorm, so that acting on N
envs, replaying a mini-batch and deploying one env compute the same function.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import torch
from torch import nn

from disagg.envs.spec import EnvSpec, ObsSpec
from disagg.rl.models import MIN_STD, ImageEncoder, ModelCfg, RecurrentCore, State, mlp
from disagg.rl.normalizers import RunningNorm

STUDENT_KIND = "student"
"""`kind` of a student checkpoint (a `disagg train` checkpoint has none)."""


@dataclass
class StudentCfg:
  """The student network."""

  encoder: Literal["cnn", "resnet18"] = "cnn"
  """Per-view image encoder: the paper's small CNN (`model.conv_channels`) or a ResNet-18 (random init)."""
  model: ModelCfg = field(default_factory=ModelCfg)
  """Sizes (its actor fields: convs, embedding per view, LSTM, MLP, log-std, normalization)."""
  actor_groups: tuple[str, ...] | None = None
  """Observation groups the student reads (default: proprio and the task's RGB group, e.g. stereo_rgb)."""
  aux_group: str = "object_pos"
  """The observation group the auxiliary head predicts (a label, never an input)."""
  aux_mlp: tuple[int, ...] = (512, 256)
  """Hidden layers of the auxiliary head (DextrAH's)."""
  image_size: str | None = None
  """WIDTHxHEIGHT the student is built for (default: whatever the cameras render); a size the cameras do
  not render is refused."""


class _BasicBlock(nn.Module):
  def __init__(self, cin: int, cout: int, stride: int) -> None:
    super().__init__()
    self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
    self.norm1 = nn.GroupNorm(8, cout)
    self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
    self.norm2 = nn.GroupNorm(8, cout)
    self.down = (nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.GroupNorm(8, cout))
                 if stride != 1 or cin != cout else nn.Identity())

  def forward(self, x: torch.Tensor) -> torch.Tensor:
    y = torch.relu(self.norm1(self.conv1(x)))
    return torch.relu(self.norm2(self.conv2(y)) + self.down(x))


def resnet18_trunk(in_channels: int) -> nn.Sequential:
  """ResNet-18 (BasicBlock, [2, 2, 2, 2], 64..512 channels) up to its global average pool: [B, 512, 1, 1]."""
  layers: list[nn.Module] = [nn.Conv2d(in_channels, 64, 7, 2, 3, bias=False), nn.GroupNorm(8, 64), nn.ReLU(),
                             nn.MaxPool2d(3, 2, 1)]
  cin = 64
  for cout, stride in ((64, 1), (128, 2), (256, 2), (512, 2)):
    layers += [_BasicBlock(cin, cout, stride), _BasicBlock(cout, cout, 1)]
    cin = cout
  return nn.Sequential(*layers, nn.AdaptiveAvgPool2d(1))


class ResNet18Encoder(ImageEncoder):
  """`ImageEncoder` (dtype conversion, chunked recompute) with a ResNet-18 trunk in place of the small CNN."""

  def __init__(self, spec: ObsSpec, cfg: ModelCfg) -> None:
    nn.Module.__init__(self)
    if len(spec.shape) != 3:
      raise ValueError(f"observation {spec.name} {spec.shape}: the ResNet-18 encoder takes one [C, H, W] view")
    self.dtype, self.cfg, self.shape = spec.dtype, cfg, tuple(spec.shape)
    self.convs = resnet18_trunk(spec.shape[0])
    self.head = nn.Linear(512, cfg.embedding_dim)


def view_spec(spec: ObsSpec) -> tuple[ObsSpec, int]:
  """One view of an image group and the number of views: [V, C, H, W] -> ([C, H, W], V); [C, H, W] -> itself, 1."""
  if len(spec.shape) == 4:
    return ObsSpec(spec.name, tuple(spec.shape[1:]), spec.dtype), spec.shape[0]
  return spec, 1


def default_student_groups(spec: EnvSpec) -> tuple[str, ...]:
  """proprio and the uint8 (RGB) image groups: what the stereo student sees."""
  rgb = tuple(o.name for o in spec.obs if o.is_image and o.dtype == "uint8")
  if not rgb:
    raise ValueError(f"observation groups {spec.names}: none is an RGB image for the student; set "
                     f"--distill.student.actor-groups")
  return (*(("proprio",) if "proprio" in spec.names else ()), *rgb)


class Student(nn.Module):
  """The student policy over `actor_groups` of `spec`; `aux_dim` outputs of the auxiliary head."""

  def __init__(self, spec: EnvSpec, cfg: StudentCfg, actor_groups: tuple[str, ...], aux_dim: int) -> None:
    super().__init__()
    m = cfg.model
    for g in actor_groups:
      spec.group(g)
    self.cfg, self.actor_groups = cfg, tuple(actor_groups)
    self.image_groups = tuple(g for g in actor_groups if spec.group(g).is_image)
    self.vector_groups = tuple(g for g in actor_groups if g not in self.image_groups)
    self.shapes = {g: spec.group(g).shape for g in actor_groups}
    self.norms = nn.ModuleDict({g: RunningNorm(spec.group(g).shape, eps=m.obs_eps, clip=m.obs_clip)
                                for g in self.vector_groups if m.normalize_obs})
    encoder = ResNet18Encoder if cfg.encoder == "resnet18" else ImageEncoder
    views = {g: view_spec(spec.group(g)) for g in self.image_groups}
    self.views = {g: n for g, (_, n) in views.items()}
    self.encoders = nn.ModuleDict({g: encoder(one, m) for g, (one, _) in views.items()})
    in_dim = m.embedding_dim * sum(self.views.values()) + sum(math.prod(self.shapes[g]) for g in self.vector_groups)
    self.core = RecurrentCore(in_dim, m.actor_rnn_hidden, m.actor_rnn_layers)
    self.actor_mlp = mlp([self.core.out_dim, *m.actor_mlp])
    self.mu = nn.Linear(m.actor_mlp[-1] if m.actor_mlp else self.core.out_dim, spec.action_dim)
    self.std_type = m.std_type
    if m.std_type == "log":
      self.log_std = nn.Parameter(torch.full((spec.action_dim,), m.init_log_std))
    else:
      self.std_param = nn.Parameter(torch.full((spec.action_dim,), math.exp(m.init_log_std)))
    self.aux = nn.Sequential(mlp([self.core.out_dim, *cfg.aux_mlp]),
                             nn.Linear(cfg.aux_mlp[-1] if cfg.aux_mlp else self.core.out_dim, aux_dim))

  def action_log_std(self) -> torch.Tensor:
    """[A] the Gaussian's log std."""
    if self.std_type == "log":
      return self.log_std
    return self.std_param.clamp(min=MIN_STD).log()

  def initial_state(self, n: int, device) -> State:
    return self.core.initial_state(n, device)

  def update_normalizers(self, obs: dict[str, torch.Tensor], reduce=None) -> None:
    for g, norm in self.norms.items():
      norm.update(obs[g], reduce)

  def features(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
    """[N, in]: each view's embedding (views of a group share its encoder), then the normalized vectors;
    observations may have any leading dims (N = their product)."""
    out = []
    for g in self.image_groups:
      frames = obs[g].reshape(-1, *self.encoders[g].shape)  # [N * V, C, H, W] env dtype
      out.append(self.encoders[g](frames).reshape(-1, self.views[g] * self.cfg.model.embedding_dim))
    for g in self.vector_groups:
      x = obs[g].reshape(-1, *self.shapes[g])
      out.append((self.norms[g](x) if g in self.norms else x).flatten(1))
    return torch.cat(out, dim=-1)

  def heads(self, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """LSTM features [..., H] -> action mean [..., A], auxiliary prediction [..., D]."""
    return self.mu(self.actor_mlp(h)), self.aux(h)

  def sequence(self, x: torch.Tensor, state: State, starts: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Features [L, B, in] from the first-step states -> means [L, B, A], auxiliary predictions [L, B, D]."""
    return self.heads(self.core.sequence(x, state, starts))

  def deploy_step(self, obs: dict[str, torch.Tensor], state: State,
                  starts: torch.Tensor) -> tuple[torch.Tensor, State, dict[str, torch.Tensor]]:
    """One step: `actor_groups` of obs [N, ...], LSTM state, starts [N] bool -> action mean [N, A], the new
    state, {aux group: [N, D]} (the object position)."""
    h, new_state = self.core(self.features(obs), state, starts)
    mean, aux = self.heads(h)
    return mean, new_state, {self.cfg.aux_group: aux}


def student_cfg_from_dict(d: dict) -> StudentCfg:
  return StudentCfg(**{**d, "model": ModelCfg.from_dict(d["model"])})


def load_student(path: Path, device) -> Student:
  """A student checkpoint's network (with its normalizers), rebuilt from the checkpoint alone, in eval mode."""
  state = torch.load(path, map_location=device, weights_only=False)
  if not isinstance(state, dict) or state.get("kind") != STUDENT_KIND:
    raise ValueError(f"--checkpoint {path}: not a student checkpoint (kind {state.get('kind') if isinstance(state, dict) else None!r}, "
                     f"expected {STUDENT_KIND!r})")
  spec = EnvSpec.from_dict(state["spec"])
  cfg = student_cfg_from_dict(state["config"]["student"])
  student = Student(spec, cfg, tuple(state["groups"]["actor"]), spec.group(cfg.aux_group).shape[0]).to(device)
  student.load_state_dict(state["student"])
  return student.eval()

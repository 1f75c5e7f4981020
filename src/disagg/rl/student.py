"""The distilled student: the stereo pair through an image encoder, fused with proprio, an LSTM, an MLP,
a Gaussian head and an auxiliary head that predicts the object's position.

Default (`encoder="dextrah"`): DextrAH-RGB's published stereo student (NVlabs/DEXTRAH
`rl_games_ppo_stereo_transformer.yaml` + `a2c_stereo_transformer.py`, what `run_distillation.py` builds with
`simulate_stereo`):

    pair --StereoEncoder (ResNet-18 + cross-attention transformer)--> e [64];  x = [norm(proprio), e]
    x -> LSTM 512 -> LayerNorm -> h;  [h, x] -> MLP [512, 512, 256] (ELU) -> m -> mu (learned log-std)
    [m, x] -> aux MLP [512, 256] (ELU) -> linear -> object position

Ours (`encoder="cnn"` or `"resnet18"`, `rnn_layer_norm=False`, `skip_input=False`): each view through one
shared encoder (the paper's small CNN, `model.conv_*`, `embedding_dim` per view; or a GroupNorm ResNet-18
per view, random init, so that acting on N envs, replaying a mini-batch and deploying one env compute the
same function), [e_l, e_r, norm(proprio)] -> LSTM -> h; h -> MLP -> mu; h -> aux MLP. Both ResNets are
written here, not taken from torchvision, whose compiled operators do not load with this torch.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal

import torch
from torch import nn

from disagg.envs.spec import EnvSpec, ObsSpec
from disagg.rl.models import MIN_STD, ImageEncoder, ModelCfg, RecurrentCore, State, mlp
from disagg.rl.normalizers import RunningNorm
from disagg.rl.stereo_encoder import StereoEncoder

STUDENT_KIND = "student"
"""`kind` of a student checkpoint (a `disagg train` checkpoint has none)."""


@dataclass
class StudentCfg:
  """The student network."""

  encoder: Literal["dextrah", "cnn", "resnet18"] = "dextrah"
  """Image encoder: DextrAH-RGB's stereo ResNet-18 + transformer (one 64-d embedding per pair), or per view
  the paper's small CNN (`model.conv_*`) or a GroupNorm ResNet-18 (random init)."""
  model: ModelCfg = field(default_factory=lambda: ModelCfg(actor_rnn_hidden=512, actor_rnn_layers=1))
  """Sizes (its actor fields: convs, embedding per view, LSTM, MLP, log-std, normalization; DextrAH-RGB's
  LSTM: 1 x 512); the critic fields are refused (a student has no critic)."""
  pretrained: Path | None = None
  """A local torchvision ResNet-18 state dict loaded into the dextrah encoder's backbone before training
  (DextrAH-RGB starts from ImageNet weights; nothing is downloaded)."""
  frozen_backbone_steps: int = 5000
  """Env steps at the start of distillation during which the dextrah encoder's ResNet gets no gradient
  (DextrAH-RGB's `finetune_backbone` is off for its first 5000 steps)."""
  rnn_layer_norm: bool = True
  """LayerNorm on the LSTM's output (DextrAH-RGB's `rnn.layer_norm`)."""
  skip_input: bool = True
  """The MLP also reads the LSTM's input, and the aux head the MLP's output and the LSTM's input
  (DextrAH-RGB's `before_mlp` wiring); off: both read the LSTM's output alone."""
  actor_groups: tuple[str, ...] | None = None
  """Observation groups the student reads (default: proprio and the task's RGB group, e.g. stereo_rgb)."""
  aux_group: str = "object_pos"
  """The observation group the auxiliary head predicts (a label, never an input)."""
  aux_mlp: tuple[int, ...] = (512, 256)
  """Hidden layers of the auxiliary head (DextrAH's)."""
  image_size: str | None = None
  """WIDTHxHEIGHT the student is built for (default: whatever the cameras render); a size the cameras do
  not render is refused."""

  def __post_init__(self) -> None:
    if self.frozen_backbone_steps < 0:
      raise ValueError(f"--distill.student.frozen-backbone-steps {self.frozen_backbone_steps}: must be >= 0")
    if self.pretrained is not None and self.encoder != "dextrah":
      raise ValueError(f"--distill.student.pretrained {self.pretrained}: loads the dextrah encoder's ResNet-18; "
                       f"--distill.student.encoder {self.encoder} has none to load (ours is GroupNorm, random init)")
    if self.pretrained is not None and not Path(self.pretrained).is_file():
      raise ValueError(f"--distill.student.pretrained {self.pretrained}: no such file")
    self.refuse_unused()

  def unused_fields(self, depth_groups: bool = False) -> list[str]:
    """The `model` fields this student does not read (`depth_groups`: whether it reads a depth group)."""
    unused = [f for f in ModelCfg.__dataclass_fields__ if f.startswith("critic_")]
    unused += ["obs_norm_schedule"]  # distillation's own: see distill.py
    if self.encoder != "cnn":
      unused += ["conv_channels", "conv_kernel", "conv_stride"]
    if self.encoder == "dextrah":
      unused += ["embedding_dim"]
    if self.encoder != "cnn" and not depth_groups:
      unused += ["depth_near_mm", "depth_far_mm"]
    return unused

  def refuse_unused(self, depth_groups: bool = False) -> None:
    """Every `model` field the student does not read, set away from its default, is refused by name."""
    default, unused = ModelCfg(), self.unused_fields(depth_groups)
    given = [f for f in unused if getattr(self.model, f) != getattr(default, f)]
    if given:
      name = given[0].replace("_", "-")
      raise ValueError(f"--distill.student.model.{name} {getattr(self.model, given[0])}: the student with "
                       f"--distill.student.encoder {self.encoder} does not use it (unused here: "
                       f"{', '.join(f.replace('_', '-') for f in unused)})")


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
    cfg.refuse_unused(any(spec.group(g).dtype == "uint16" for g in self.image_groups))
    if cfg.encoder == "dextrah":
      self.views = {g: 1 for g in self.image_groups}  # the pair is one input
      self.encoders = nn.ModuleDict({g: StereoEncoder(spec.group(g), m) for g in self.image_groups})
    else:
      encoder = ResNet18Encoder if cfg.encoder == "resnet18" else ImageEncoder
      views = {g: view_spec(spec.group(g)) for g in self.image_groups}
      self.views = {g: n for g, (_, n) in views.items()}
      self.encoders = nn.ModuleDict({g: encoder(one, m) for g, (one, _) in views.items()})
    self.embed = {g: getattr(self.encoders[g], "out_dim", m.embedding_dim) for g in self.image_groups}
    in_dim = (sum(self.embed[g] * self.views[g] for g in self.image_groups)
              + sum(math.prod(self.shapes[g]) for g in self.vector_groups))
    self.core = RecurrentCore(in_dim, m.actor_rnn_hidden, m.actor_rnn_layers)
    self.rnn_norm = nn.LayerNorm(self.core.out_dim) if cfg.rnn_layer_norm and self.core.lstm is not None else None
    skip = in_dim if cfg.skip_input else 0
    self.actor_mlp = mlp([self.core.out_dim + skip, *m.actor_mlp])
    head_in = m.actor_mlp[-1] if m.actor_mlp else self.core.out_dim + skip
    self.mu = nn.Linear(head_in, spec.action_dim)
    self.std_type = m.std_type
    log_std = m.initial_log_std(spec.action_dim)
    if m.std_type == "log":
      self.log_std = nn.Parameter(log_std)
    else:
      self.std_param = nn.Parameter(log_std.exp())
    aux_in = head_in + skip if cfg.skip_input else self.core.out_dim
    self.aux = nn.Sequential(mlp([aux_in, *cfg.aux_mlp]),
                             nn.Linear(cfg.aux_mlp[-1] if cfg.aux_mlp else aux_in, aux_dim))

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
      frames = obs[g].reshape(-1, *self.encoders[g].shape)  # [N * V, C, H, W] (a pair: [N, 2, C, H, W]) env dtype
      out.append(self.encoders[g](frames).reshape(-1, self.views[g] * self.embed[g]))
    for g in self.vector_groups:
      x = obs[g].reshape(-1, *self.shapes[g])
      out.append((self.norms[g](x) if g in self.norms else x).flatten(1))
    return torch.cat(out, dim=-1)

  def heads(self, h: torch.Tensor, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """LSTM outputs [..., H] and its inputs [..., in] -> action mean [..., A], auxiliary prediction [..., D]."""
    if self.rnn_norm is not None:
      h = self.rnn_norm(h)
    if not self.cfg.skip_input:
      return self.mu(self.actor_mlp(h)), self.aux(h)
    m = self.actor_mlp(torch.cat([h, x], dim=-1))
    return self.mu(m), self.aux(torch.cat([m, x], dim=-1))

  def sequence(self, x: torch.Tensor, state: State, starts: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Features [L, B, in] from the first-step states -> means [L, B, A], auxiliary predictions [L, B, D]."""
    return self.heads(self.core.sequence(x, state, starts), x)

  def set_backbone_training(self, on: bool) -> None:
    """Whether the dextrah encoder's ResNet gets gradients (no effect on the other encoders)."""
    for encoder in self.encoders.values():
      if isinstance(encoder, StereoEncoder):
        encoder.train_backbone = on

  def load_pretrained(self, path: Path) -> None:
    for encoder in self.encoders.values():
      encoder.load_backbone(Path(path))

  def deploy_step(self, obs: dict[str, torch.Tensor], state: State,
                  starts: torch.Tensor) -> tuple[torch.Tensor, State, dict[str, torch.Tensor]]:
    """One step: `actor_groups` of obs [N, ...], LSTM state, starts [N] bool -> action mean [N, A], the new
    state, {aux group: [N, D]} (the object position)."""
    x = self.features(obs)
    h, new_state = self.core(x, state, starts)
    mean, aux = self.heads(h, x)
    return mean, new_state, {self.cfg.aux_group: aux}


def student_cfg_from_dict(d: dict) -> StudentCfg:
  """A config as `asdict` wrote it; one from before the dextrah student has its wiring (no LSTM LayerNorm, no
  skip inputs), and its pretrained file is not needed (the weights are in the checkpoint)."""
  d = {"rnn_layer_norm": False, "skip_input": False, **d, "pretrained": None}
  model = ModelCfg.from_dict(d["model"])
  # Older checkpoints kept fields the student never read (a toy's critic sizes): back to their defaults.
  unused = StudentCfg(encoder=d.get("encoder", "cnn")).unused_fields(depth_groups=True)
  model = replace(model, **{f: getattr(ModelCfg(), f) for f in unused})
  return StudentCfg(**{**d, "model": model, "aux_mlp": tuple(d["aux_mlp"]),
                       "actor_groups": tuple(d["actor_groups"]) if d.get("actor_groups") else d.get("actor_groups")})


def load_student(path: Path, device, float32: bool = False) -> Student:
  """A student checkpoint's network (with its normalizers), rebuilt from the checkpoint alone, in eval mode;
  `float32` drops its bf16 autocast (the weights are float32 either way)."""
  state = torch.load(path, map_location=device, weights_only=False)
  if not isinstance(state, dict) or state.get("kind") != STUDENT_KIND:
    raise ValueError(f"--checkpoint {path}: not a student checkpoint (kind {state.get('kind') if isinstance(state, dict) else None!r}, "
                     f"expected {STUDENT_KIND!r})")
  spec = EnvSpec.from_dict(state["spec"])
  cfg = student_cfg_from_dict(state["config"]["student"])
  if float32:
    cfg = replace(cfg, model=replace(cfg.model, bf16_encoder=False))
  student = Student(spec, cfg, tuple(state["groups"]["actor"]), spec.group(cfg.aux_group).shape[0]).to(device)
  student.load_state_dict(state["student"])
  return student.eval()

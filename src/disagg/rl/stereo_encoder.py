"""DextrAH-RGB's stereo encoder (NVlabs/DEXTRAH `distillation/stereo_encoder.py`, `StereoEncoder(backbone=
"resnet")`, the network of `a2c_stereo_transformer.py` that `run_distillation.py` builds for the stereo student):

    left, right (ImageNet-normalized) --ResNet-18 to layer4, 1x1 conv 512->128, ReLU, adaptive avg pool 8x16-->
    [2, 128, 128] -> 256 tokens of 128 (a token is one channel's pooled 8x16 map, as DEXTRAH's reshape makes it)
    -> linear, learned position embedding, a CLS token -> 2 pre-LN blocks (attention whose float mask adds 1 to
    the logits between the two images, GELU MLP x4, dropout 0.1) -> LayerNorm, linear -> CLS -> 128, GELU, 64

The ResNet-18 is written here with torchvision's module names and BatchNorm, so a torchvision ResNet-18
state dict (e.g. its ImageNet weights saved with `torch.save(model.state_dict(), PATH)`) loads into it with
`load_backbone`; torchvision itself is not imported (its compiled operators do not load with this torch).
"""

from __future__ import annotations

from pathlib import Path

import torch
import torch.nn.functional as F
import torch.utils.checkpoint
from torch import nn

from disagg.envs.spec import ObsSpec

TOKENS = 128
"""Tokens per image (the 1x1 conv's channels) and their width (the 8 x 16 pooled map)."""
POOL = (8, 16)
EMBED = 128
"""The transformer's width (DEXTRAH's MODEL_SETTINGS["resnet"]["n_embd"])."""
OUT_DIM = 64
"""The pair's embedding (DEXTRAH's out_layer)."""
IMAGENET_MEAN, IMAGENET_STD = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)


class BasicBlock(nn.Module):
  """torchvision's BasicBlock: its names (conv1, bn1, conv2, bn2, downsample) so its weights load."""

  def __init__(self, cin: int, cout: int, stride: int) -> None:
    super().__init__()
    self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
    self.bn1 = nn.BatchNorm2d(cout)
    self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
    self.bn2 = nn.BatchNorm2d(cout)
    self.downsample = (nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))
                       if stride != 1 or cin != cout else None)

  def forward(self, x: torch.Tensor) -> torch.Tensor:
    y = self.bn2(self.conv2(F.relu(self.bn1(self.conv1(x)))))
    return F.relu(y + (x if self.downsample is None else self.downsample(x)))


class ResNet18(nn.Module):
  """torchvision's resnet18 up to layer4 ([B, 512, H/32, W/32]), its avgpool and fc left out."""

  def __init__(self) -> None:
    super().__init__()
    self.conv1 = nn.Conv2d(3, 64, 7, 2, 3, bias=False)
    self.bn1 = nn.BatchNorm2d(64)
    self.maxpool = nn.MaxPool2d(3, 2, 1)
    cin = 64
    for i, (cout, stride) in enumerate(((64, 1), (128, 2), (256, 2), (512, 2)), start=1):
      setattr(self, f"layer{i}", nn.Sequential(BasicBlock(cin, cout, stride), BasicBlock(cout, cout, 1)))
      cin = cout

  def forward(self, x: torch.Tensor) -> torch.Tensor:
    x = self.maxpool(F.relu(self.bn1(self.conv1(x))))
    return self.layer4(self.layer3(self.layer2(self.layer1(x))))


class CrossAttention(nn.Module):
  """DEXTRAH's CrossOnlyAttention. Its mask is a float 0/1 tensor, which scaled_dot_product_attention adds to
  the logits: the cross-image pairs (and the CLS row and column) get +1, no pair is excluded. Kept so."""

  def __init__(self, width: int, heads: int, tokens: int, dropout: float) -> None:
    super().__init__()
    self.heads, self.dropout = heads, dropout
    self.c_attn = nn.Linear(width, 3 * width)
    self.c_proj = nn.Linear(width, width)
    self.resid_dropout = nn.Dropout(dropout)
    images = torch.zeros(2 * tokens, 2 * tokens)
    images[:tokens, tokens:] = 1
    images[tokens:, :tokens] = 1
    mask = torch.ones(2 * tokens + 1, 2 * tokens + 1)
    mask[1:, 1:] = images
    self.register_buffer("cross_mask", mask.view(1, 1, *mask.shape), persistent=False)

  def forward(self, x: torch.Tensor) -> torch.Tensor:
    b, t, c = x.shape
    q, k, v = (y.view(b, t, self.heads, c // self.heads).transpose(1, 2) for y in self.c_attn(x).split(c, dim=2))
    y = F.scaled_dot_product_attention(q, k, v, attn_mask=self.cross_mask.to(q.dtype),
                                       dropout_p=self.dropout if self.training else 0.0)
    return self.resid_dropout(self.c_proj(y.transpose(1, 2).reshape(b, t, c)))


class Block(nn.Module):
  def __init__(self, width: int, heads: int, tokens: int, dropout: float) -> None:
    super().__init__()
    self.ln1, self.ln2 = nn.LayerNorm(width), nn.LayerNorm(width)
    self.attn = CrossAttention(width, heads, tokens, dropout)
    self.mlp = nn.Sequential(nn.Linear(width, 4 * width, bias=False), nn.GELU(),
                             nn.Linear(4 * width, width, bias=False), nn.Dropout(dropout))

  def forward(self, x: torch.Tensor) -> torch.Tensor:
    x = x + self.attn(self.ln1(x))
    return x + self.mlp(self.ln2(x))


class StereoEncoder(nn.Module):
  """A [..., 2, 3, H, W] uint8 stereo group -> [N, 64] float (N = the leading dims' product): one embedding of
  the pair, not one per view. `train_backbone` False runs the ResNet without gradients (DEXTRAH's first 5000
  steps); `cfg`'s bf16_encoder, recompute_encoder and encoder_chunk apply as to the small CNN."""

  def __init__(self, spec: ObsSpec, cfg, heads: int = 4, layers: int = 2, dropout: float = 0.1) -> None:
    super().__init__()
    if len(spec.shape) != 4 or spec.shape[:2] != (2, 3) or spec.dtype != "uint8":
      raise ValueError(f"--distill.student.encoder dextrah: group {spec.name} is {spec.dtype} {spec.shape}; the "
                       f"stereo encoder takes a uint8 [2, 3, H, W] stereo RGB pair (accepted encoders for other "
                       f"groups: cnn, resnet18)")
    self.cfg, self.shape, self.out_dim = cfg, tuple(spec.shape), OUT_DIM
    self.train_backbone = True
    self.resnet18 = ResNet18()
    self.downproject = nn.Sequential(nn.Conv2d(512, TOKENS, 1), nn.ReLU(), nn.AdaptiveAvgPool2d(POOL))
    self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
    self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
    tokens = 2 * TOKENS
    self.input_layer = nn.Sequential(nn.Linear(POOL[0] * POOL[1], EMBED), nn.Dropout(dropout))
    self.weight_pos_embed = nn.Embedding(tokens, EMBED)
    self.embd_token = nn.Parameter(torch.randn(1, 1, EMBED))
    self.blocks = nn.Sequential(*[Block(EMBED, heads, TOKENS, dropout) for _ in range(layers)])
    self.output_layer = nn.Sequential(nn.LayerNorm(EMBED), nn.Linear(EMBED, EMBED))
    self.out_layer = nn.Sequential(nn.Linear(EMBED, 128), nn.GELU(), nn.Linear(128, OUT_DIM))

  def load_backbone(self, path: Path) -> None:
    """A torchvision ResNet-18 state dict from a local file into the backbone (its fc.* dropped); any other
    missing or unexpected key is refused by name."""
    try:
      state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:
      raise ValueError(f"--distill.student.pretrained {path}: not a readable state dict "
                       f"({type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''})") from err
    if not isinstance(state, dict):
      raise ValueError(f"--distill.student.pretrained {path}: holds a {type(state).__name__}, not a state dict")
    state = {k: v for k, v in state.items() if not k.startswith("fc.")}
    own = self.resnet18.state_dict()
    missing, unexpected = sorted(set(own) - set(state)), sorted(set(state) - set(own))
    if missing or unexpected:
      raise ValueError(f"--distill.student.pretrained {path}: not a torchvision ResNet-18 state dict (missing "
                       f"{missing[:3]}, unexpected {unexpected[:3]})")
    wrong = [k for k in own if own[k].shape != state[k].shape]
    if wrong:
      raise ValueError(f"--distill.student.pretrained {path}: {wrong[0]} is {tuple(state[wrong[0]].shape)}, "
                       f"expected {tuple(own[wrong[0]].shape)}")
    self.resnet18.load_state_dict(state)

  def _encode(self, pairs: torch.Tensor) -> torch.Tensor:
    """[B, 2, 3, H, W] uint8 -> [B, 64]."""
    b = pairs.shape[0]
    x = (pairs.reshape(b * 2, *self.shape[1:]).float() / 255.0 - self.mean) / self.std
    with torch.autocast(x.device.type, dtype=torch.bfloat16, enabled=self.cfg.bf16_encoder):
      with torch.set_grad_enabled(torch.is_grad_enabled() and self.train_backbone):
        x = self.resnet18(x)
      x = self.downproject(x).reshape(b, 2 * TOKENS, POOL[0] * POOL[1])  # [B, left then right tokens, 128]
      x = self.input_layer(x) + self.weight_pos_embed.weight
      x = torch.cat([self.embd_token.expand(b, 1, EMBED).to(x.dtype), x], dim=1)
      x = self.output_layer(self.blocks(x))
      out = self.out_layer(x[:, 0])
    return out.float()

  def forward(self, x: torch.Tensor) -> torch.Tensor:
    pairs = x.reshape(-1, *self.shape)
    if not (self.cfg.recompute_encoder and torch.is_grad_enabled()):
      return self._encode(pairs)
    # As ImageEncoder: one checkpoint per chunk of pairs, so backward rebuilds one chunk's activations at a
    # time. Dropout draws random numbers, so the RNG state is stashed per chunk (the recompute draws the same).
    chunks = pairs.split(max(self.cfg.encoder_chunk // 2, 1) if self.cfg.encoder_chunk else max(len(pairs), 1))
    return torch.cat([torch.utils.checkpoint.checkpoint(self._encode, c, use_reentrant=False,
                                                        preserve_rng_state=True) for c in chunks])

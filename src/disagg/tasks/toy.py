"""Pure-PyTorch toy tasks for tests and smoke runs; they speak the env-group interface directly.

`Disagg-Toy-Memory`: a cue of +-1 is shown at the first step only; at the last step of the episode the
policy must output it (reward -(a0 - cue)^2 there, 0 elsewhere). A memoryless policy at best scores -1 per
episode; the LSTM can score ~0.
`Disagg-Toy-PixelReach`: a target marked in a small depth image (uint16 mm, like the grasp camera) must
be pointed at (reward -|a - target| each step); proprio carries no hint. An image-blind policy at best
scores about -0.77 per step.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from disagg.envs.spec import EnvGroup, EnvSpec, ObsSpec, StepBatch


@dataclass
class ToyCfg:
  """Knobs of the toy tasks."""

  memory_length: int = 6
  """Steps of a Memory episode (the cue at step 0, the answer at the last)."""
  pixel_size: int = 16
  """Side of the PixelReach image [px]."""
  pixel_episode_length: int = 8
  """Steps of a PixelReach episode (one target per episode)."""
  near_mm: int = 500
  """Depth of the PixelReach target [mm]."""
  far_mm: int = 1300
  """Depth of the PixelReach background [mm]."""


class _ToyEnvs(EnvGroup):
  """Shared bookkeeping: time step, running return, seeded generator, exact state for checkpoints."""

  def __init__(self, num_envs: int, episode_length: int, device: str, seed: int) -> None:
    if num_envs < 1:
      raise ValueError(f"--num-envs {num_envs}: must be >= 1")
    self.num_envs, self.episode_length = num_envs, episode_length
    self.device = torch.device(device)
    self.generator = torch.Generator(device=self.device).manual_seed(seed)
    self.t = torch.zeros(num_envs, dtype=torch.long, device=self.device)
    self.ret = torch.zeros(num_envs, device=self.device)

  def _new_episodes(self, mask: torch.Tensor) -> None:
    raise NotImplementedError

  def _observe(self) -> dict[str, torch.Tensor]:
    raise NotImplementedError

  def _reward(self, actions: torch.Tensor) -> torch.Tensor:
    raise NotImplementedError

  def reset(self) -> dict[str, torch.Tensor]:
    self.t.zero_()
    self.ret.zero_()
    self._new_episodes(torch.ones(self.num_envs, dtype=torch.bool, device=self.device))
    return self._observe()

  def step(self, actions: torch.Tensor) -> StepBatch:
    reward = self._reward(actions.to(self.device))
    self.t += 1
    self.ret += reward
    # The fixed length is the task's own horizon (nothing follows it), so the last step is terminal, not a
    # time-out: a time-out would bootstrap an infinite tail from the last state's value, which a critic
    # that does not see the time step (PixelReach) must then fit at ~1 / (1 - gamma) times a step's reward.
    terminated = self.t >= self.episode_length
    episode_return, episode_length = self.ret.clone(), self.t.clone()
    self.t[terminated] = 0
    self.ret[terminated] = 0.0
    self._new_episodes(terminated)
    truncated = torch.zeros_like(terminated)
    return StepBatch(obs=self._observe(), reward=reward, terminated=terminated, truncated=truncated,
                     episode_return=episode_return, episode_length=episode_length,
                     episode_success=torch.zeros_like(terminated))

  STATE = ("t", "ret")
  """Attributes that change while the envs run (with the generator: all a checkpoint needs)."""

  def state_dict(self) -> dict:
    return {k: getattr(self, k).clone() for k in self.STATE} | {"generator": self.generator.get_state()}

  def load_state_dict(self, state: dict) -> None:
    self.generator.set_state(state["generator"])
    for k in self.STATE:
      getattr(self, k).copy_(state[k])

  def close(self) -> None:
    pass


def counter_bits(seed: int, index: torch.Tensor, counter: torch.Tensor) -> torch.Tensor:
  """A pseudo-random bit per (seed, index, counter), the same however the envs are split across processes."""
  x = index * 0x9E3779B1 + counter * 0x85EBCA77 + seed * 0xC2B2AE3D + 0x27D4EB2F
  for shift, mult in ((33, 0xFF51AFD7), (29, 0xC4CEB9FE), (32, 1)):
    x = (x ^ (x >> shift)) * mult
  return (x >> 17) & 1


class MemoryEnvs(_ToyEnvs):
  """Its cues depend only on (seed, global env index, episode count): deterministic under any split."""

  STATE = (*_ToyEnvs.STATE, "cue", "episode", "seed")

  def __init__(self, num_envs: int, device: str = "cpu", seed: int = 0, cfg: ToyCfg | None = None,
               env_offset: int = 0) -> None:
    cfg = cfg or ToyCfg()
    super().__init__(num_envs, cfg.memory_length, device, seed)
    self.seed = torch.tensor(seed, dtype=torch.long, device=self.device)
    self.index = torch.arange(env_offset, env_offset + num_envs, device=self.device)
    self.episode = torch.zeros(num_envs, dtype=torch.long, device=self.device)
    self.cue = torch.zeros(num_envs, device=self.device)
    self.spec = EnvSpec(obs=(ObsSpec("proprio", (2,), "float32"), ObsSpec("privileged", (2,), "float32")),
                        action_dim=1, num_envs=num_envs, episode_length=cfg.memory_length)

  def _new_episodes(self, mask):
    self.episode += mask.long()  # episode counts start at 1
    signs = counter_bits(self.seed, self.index, self.episode) * 2 - 1
    self.cue.copy_(torch.where(mask, signs.float(), self.cue))

  def _observe(self):
    phase = self.t.float() / self.episode_length
    shown = torch.where(self.t == 0, self.cue, torch.zeros_like(self.cue))
    return {"proprio": torch.stack([shown, phase], dim=-1),  # [N, 2] float32
            "privileged": torch.stack([self.cue, phase], dim=-1)}

  def _reward(self, actions):
    last = self.t == self.episode_length - 1
    return torch.where(last, -(actions[:, 0] - self.cue).square(), torch.zeros_like(self.cue))


class PixelReachEnvs(_ToyEnvs):
  STATE = (*_ToyEnvs.STATE, "target")

  def __init__(self, num_envs: int, device: str = "cpu", seed: int = 0, cfg: ToyCfg | None = None) -> None:
    self.cfg = cfg = cfg or ToyCfg()
    super().__init__(num_envs, cfg.pixel_episode_length, device, seed)
    self.target = torch.zeros(num_envs, 2, device=self.device)
    s = cfg.pixel_size
    self.spec = EnvSpec(obs=(ObsSpec("proprio", (1,), "float32"), ObsSpec("privileged", (2,), "float32"),
                             ObsSpec("depth", (1, s, s), "uint16")),
                        action_dim=2, num_envs=num_envs, episode_length=cfg.pixel_episode_length)
    coords = (torch.arange(s, device=self.device).float() + 0.5) / s * 2 - 1
    self.grid_y, self.grid_x = torch.meshgrid(coords, coords, indexing="ij")

  def _new_episodes(self, mask):
    fresh = torch.rand(self.num_envs, 2, generator=self.generator, device=self.device) * 1.6 - 0.8
    self.target.copy_(torch.where(mask.unsqueeze(-1), fresh, self.target))

  def _observe(self):
    s = self.cfg.pixel_size
    dist = torch.hypot(self.grid_x - self.target[:, 0, None, None], self.grid_y - self.target[:, 1, None, None])
    blob = dist < 2.5 / s
    depth = torch.where(blob, self.cfg.near_mm, self.cfg.far_mm).to(torch.uint16)  # [N, S, S]
    return {"proprio": torch.zeros(self.num_envs, 1, device=self.device),
            "privileged": self.target.clone(), "depth": depth.unsqueeze(1)}

  def _reward(self, actions):
    return -(actions - self.target).norm(dim=-1)


class PixelReachDistillEnvs(PixelReachEnvs):
  """PixelReach for distillation: the target (x, y) at a depth z drawn per episode, seen three ways at once:
  as a vector (`object`, a state teacher's input), in the depth image (`depth`, a depth teacher's) and as
  a stereo RGB pair (`stereo_rgb`, the student's: a bright blob on grey, shifted by a disparity that falls
  with z); `object_pos` [3] = (x, y, z in m) is the student's auxiliary target."""

  STATE = (*PixelReachEnvs.STATE, "depth_m")
  DEPTH_RANGE = (0.5, 0.9)
  """Target depths drawn per episode [m]."""
  DISPARITY = 0.15
  """Half the stereo disparity at the nearest depth, in image widths of [-1, 1] (it scales as 1 / z)."""

  def __init__(self, num_envs: int, device: str = "cpu", seed: int = 0, cfg: ToyCfg | None = None) -> None:
    self.depth_m = torch.zeros(num_envs, device=device)
    super().__init__(num_envs, device, seed, cfg)
    s = self.cfg.pixel_size
    self.spec = EnvSpec(obs=(*self.spec.obs, ObsSpec("object", (2,), "float32"),
                             ObsSpec("stereo_rgb", (2, 3, s, s), "uint8"), ObsSpec("object_pos", (3,), "float32")),
                        action_dim=2, num_envs=num_envs, episode_length=self.cfg.pixel_episode_length)

  def _new_episodes(self, mask):
    super()._new_episodes(mask)
    lo, hi = self.DEPTH_RANGE
    fresh = lo + torch.rand(self.num_envs, generator=self.generator, device=self.device) * (hi - lo)
    self.depth_m.copy_(torch.where(mask, fresh, self.depth_m))

  def _blob(self, shift: torch.Tensor) -> torch.Tensor:
    """[N, S, S] bool: the target's disc, moved right by `shift` [N]."""
    dx = self.grid_x - (self.target[:, 0] + shift)[:, None, None]
    dist = torch.hypot(dx, self.grid_y - self.target[:, 1, None, None])
    return dist < 2.5 / self.cfg.pixel_size

  def _observe(self):
    obs = super()._observe()
    depth_mm = (self.depth_m * 1000).round().to(torch.uint16)[:, None, None, None]
    obs["depth"] = torch.where(obs["depth"] == self.cfg.near_mm, depth_mm, obs["depth"])
    disparity = self.DISPARITY * self.DEPTH_RANGE[0] / self.depth_m  # [N]
    views = torch.stack([self._blob(disparity), self._blob(-disparity)], dim=1)  # [N, 2, S, S] left, right
    rgb = torch.where(views, 230, 60).to(torch.uint8)
    obs["stereo_rgb"] = rgb.unsqueeze(2).expand(-1, -1, 3, -1, -1).contiguous()  # [N, 2, 3, S, S] uint8
    obs["object"] = self.target.clone()
    obs["object_pos"] = torch.cat([self.target, self.depth_m.unsqueeze(-1)], dim=-1)
    return obs


TOY_TASKS = {"Disagg-Toy-Memory": MemoryEnvs, "Disagg-Toy-PixelReach": PixelReachEnvs,
             "Disagg-Toy-PixelReachDistill": PixelReachDistillEnvs}
"""Toy task name -> env-group class."""

TOY_MODEL: dict[str, object] = {"conv_channels": (8, 16), "actor_rnn_hidden": 64, "actor_rnn_layers": 1,
                                "actor_mlp": (64,), "critic_rnn_hidden": 64, "critic_mlp": (64,)}
"""The network (ModelCfg fields) the toy tasks default to: a 64-unit LSTM and MLP solve them, and the
paper's 2 x 1024 LSTM would make a toy iteration take tens of seconds on a laptop's CPU."""

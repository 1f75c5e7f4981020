"""On-policy distillation (DAgger, as DextrAH-RGB): a frozen teacher labels every step of envs the student
mostly drives; the student learns to match the teacher's action distribution and to predict the object.

Per step, in the same envs: the teacher reads its groups (depth, or the state teacher's vectors) and gives
its action mean and log-std; the student reads its own (the stereo pair, proprio) and acts. Which of the
two drives an episode is drawn when it begins: the teacher with probability p, 1 during
`warmup_iterations`, then decaying linearly to `teacher_floor` over `mix_iterations`. Only the labels (floats)
go into the buffer, beside the student's uint8 observations. The student's image groups are augmented
(`augment.py`) before it sees them. Two update schedules:

- `step` (DextrAH-RGB's, the default): an Adam step at every env step on that step's loss, 1-step BPTT (the LSTM state is
  detached after each step), no buffer;
- `buffer` (ours): after H steps, epochs of mini-batches of whole env histories are replayed with the
  student's LSTM from the stored states (truncated BPTT over `seq_len`).

The loss, per env and step, then averaged (`loss="dextrah"`, DextrAH-RGB's `distillation.py`):

  L = sqrt(sum_a (mu_s - mu_t)^2 / sigma_t^2) + c_std ||sigma_s - sigma_t||_2 + c_aux ||p_hat - p_obj||_2

or (`loss="squared"`, ours) mean_a (mu_s - mu_t)^2 (times 1 / sigma_t^2 with `precision_weighted`) +
c_std mean_a (log sigma_s - log sigma_t)^2 + the same aux term (the object position p_obj from the env's
privileged `object_pos` group, p_hat the auxiliary head's).
The env group interface is the learner's (`EnvGroup`: local, remote sims, data-parallel learners).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Literal

import torch
from torch import nn

from disagg.envs.spec import EnvGroup
from disagg.rl.augment import AugmentCfg, Augmenter
from disagg.rl.learner import _on, _rng_state, atomic_save, perf_stats, read_resume, restore_rng
from disagg.rl.rollout_stats import RolloutStats
from disagg.rl.student import STUDENT_KIND, Student, StudentCfg, default_student_groups
from disagg.rl.distill_storage import DistillStorage
from disagg.rl.teacher import Teacher, check_teacher_fits

CHECKPOINT_VERSION = 2
RECORD_ENVS, RECORD_STEPS = 2, 8
"""The first steps of the first envs of each rollout, as rendered, kept for `disagg export`'s check."""
TEACHER, STUDENT = 1, 0
"""Driver codes in the per-driver statistics."""


@dataclass
class DistillerCfg:
  """What the student learns from and how."""

  student: StudentCfg = field(default_factory=StudentCfg)
  """The student network (--distill.student.encoder cnn, its sizes, groups, aux head)."""
  augment: AugmentCfg = field(default_factory=AugmentCfg)
  """The student's image augmentation (DextrAH-RGB's list; training only)."""
  schedule: Literal["step", "buffer"] = "step"
  """Updates: `step` (DextrAH-RGB's; it measured better, docs/distillation.md): an Adam step every env step,
  1-step BPTT, no buffer; `buffer` (ours): epochs of mini-batches over each H-step rollout, `seq_len`-step
  BPTT."""
  loss: Literal["dextrah", "squared"] = "dextrah"
  """Action loss: DextrAH-RGB's per-step norms (precision-weighted L2 norm of the mean difference, L2 norm of
  the sigma difference), or ours (mean squared errors of the means and of the log-sigmas)."""
  horizon: int = 16
  """Steps per env per iteration (with the step schedule: between logs and checkpoints only)."""
  seq_len: int = 16
  """Truncated-BPTT sequence length (a divisor of the horizon; buffer schedule)."""
  epochs: int = 1
  """Passes over the rollout per iteration (buffer schedule)."""
  num_minibatches: int = 4
  """Mini-batches per epoch, split by env (buffer schedule)."""
  learning_rate: float = 1e-4
  """Adam learning rate (DextrAH's)."""
  max_grad_norm: float = 1.0
  """Gradient-norm clip."""
  aux_coef: float = 10.0
  """Weight of the object-position loss (DextrAH-RGB: 10)."""
  log_std_coef: float = 1.0
  """Weight of the log-std matching term (0: match the means only)."""
  precision_weighted: bool = False
  """With the squared loss: weight each action dimension's squared mean error by the teacher's precision
  1 / sigma^2 (the dextrah loss always weights so)."""
  warmup_iterations: int = 0
  """Iterations in which the teacher drives every episode that begins."""
  mix_iterations: int = 0
  """Then iterations over which the teacher's probability of driving an episode falls linearly to
  `teacher_floor` (0 and no warm-up: the student drives from the start, as DextrAH-RGB's runs)."""
  teacher_floor: float = 0.0
  """The teacher's probability of driving an episode after the schedule (> 0 keeps a teacher success rate
  on the same envs in the logs)."""
  sample_actions: bool = True
  """Act with a sample of the driver's Gaussian (DextrAH), not its mean."""
  clip_actions: float = 1.0
  """Actions sent to the envs are clipped to +- this (0: no clip)."""
  teacher_adr: bool = True
  """Randomize at the teacher checkpoint's ADR level (tasks with ranges; else their initial ranges)."""
  save_interval: int = 20
  """Iterations between checkpoints (one is also written at the end and on Ctrl-C)."""

  def __post_init__(self) -> None:
    for name in ("epochs", "num_minibatches", "save_interval"):
      if getattr(self, name) < 1:
        raise ValueError(f"--distill.{name.replace('_', '-')} {getattr(self, name)}: must be >= 1")
    for name in ("warmup_iterations", "mix_iterations", "aux_coef", "log_std_coef"):
      if getattr(self, name) < 0:
        raise ValueError(f"--distill.{name.replace('_', '-')} {getattr(self, name)}: must be >= 0")
    if not 0.0 <= self.teacher_floor <= 1.0:
      raise ValueError(f"--distill.teacher-floor {self.teacher_floor}: must lie in [0, 1]")
    if self.precision_weighted and self.loss == "dextrah":
      raise ValueError("--distill.precision-weighted True: applies to --distill.loss squared; the dextrah loss "
                       "always weights by the teacher's precision")
    if self.schedule == "step":
      defaults = {f.name: f.default for f in fields(DistillerCfg)}
      for name in ("seq_len", "epochs", "num_minibatches"):
        if getattr(self, name) != defaults[name]:
          raise ValueError(f"--distill.{name.replace('_', '-')} {getattr(self, name)}: only the buffer schedule "
                           f"replays a rollout; --distill.schedule step updates at every step (1-step BPTT)")

  def teacher_prob(self, iteration: int) -> float:
    """Probability that the teacher drives an episode beginning in `iteration` (0-based)."""
    if iteration < self.warmup_iterations:
      return 1.0
    into = iteration - self.warmup_iterations
    return self.teacher_floor + (1.0 - self.teacher_floor) * max(0.0, 1.0 - (into + 1) / (self.mix_iterations + 1))


def action_terms(cfg: DistillerCfg, mean: torch.Tensor, log_std: torch.Tensor, teacher_mean: torch.Tensor,
                 teacher_log_std: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
  """The mean and std terms of the action loss over [..., A] (see the module's docstring). The dextrah ones
  are DEXTRAH's `weighted_l2(mu_s, mu_t, 1 / sigma_t^2)` and `l2(sigma_s, sigma_t)`, each averaged over the
  envs (its `apply_masks` without masks is a mean); its sigma is rl_games' exp(log-std)."""
  diff = mean - teacher_mean
  if cfg.loss == "dextrah":
    mean_loss = (diff * ((-2.0 * teacher_log_std).exp() * diff)).sum(-1) ** 0.5
    std_loss = torch.norm(log_std.exp() - teacher_log_std.exp(), p=2, dim=-1)
    return mean_loss.mean(), std_loss.mean()
  squared = diff.square()
  if cfg.precision_weighted:
    squared = squared * (-2.0 * teacher_log_std).exp()
  return squared.mean(), (log_std - teacher_log_std).square().mean()


class Distiller:
  """Owns the student, its optimizer and buffer, and the frozen teacher; drives an env group."""

  def __init__(self, envs, cfg: DistillerCfg, teacher: Teacher, device, task: str, seed: int = 0,
               collective=None, env_offset: int = 0, total_envs: int | None = None,
               task_cfg: dict | None = None) -> None:
    """`task_cfg`: the student's task config (as `asdict`), kept in checkpoints for play and eval."""
    self.task_cfg = task_cfg
    if not isinstance(envs, EnvGroup):
      raise TypeError(f"{type(envs).__name__} is not an env group: subclass disagg.envs.spec.EnvGroup")
    if envs.phases != 1:
      raise ValueError(f"--pipeline {envs.phases}: distillation steps its envs in one part (--pipeline 1)")
    spec = envs.spec
    check_teacher_fits(teacher, spec, task)
    groups = cfg.student.actor_groups or default_student_groups(spec)
    aux = cfg.student.aux_group
    for name, what in [(g, "--distill.student.actor-groups") for g in groups] + [(aux, "--distill.student.aux-group")]:
      if name not in spec.names:
        raise ValueError(f"{what} {name}: --task {task} emits no such group (it has {', '.join(spec.names)})")
    if spec.group(aux).is_image or len(spec.group(aux).shape) != 1:
      raise ValueError(f"--distill.student.aux-group {aux}: must be a vector group, not {spec.group(aux).shape}")
    size = cfg.student.image_size
    for g in (g for g in groups if spec.group(g).is_image and size is not None):
      height, width = spec.group(g).shape[-2:]
      if size != f"{width}x{height}":
        raise ValueError(f"--distill.student.image-size {size}: the cameras render {width}x{height} (group {g} "
                         f"{spec.group(g).shape})")
    if not 1 <= cfg.num_minibatches <= spec.num_envs:
      raise ValueError(f"--distill.num-minibatches {cfg.num_minibatches}: must lie in [1, num_envs={spec.num_envs}]")
    self.envs, self.cfg, self.device, self.task = envs, cfg, torch.device(device), task
    self.teacher, self.collective = teacher, collective
    self.env_offset, self.total_envs = env_offset, total_envs or spec.num_envs
    torch.manual_seed(seed)
    self.student = Student(spec, cfg.student, tuple(groups), spec.group(aux).shape[0]).to(self.device)
    if cfg.student.pretrained is not None:
      self.student.load_pretrained(cfg.student.pretrained)
    self.augmenter = Augmenter(cfg.augment, spec, self.student.actor_groups, self.device, seed + 2)
    self.teacher_policy = teacher.policy.to(self.device)
    self.optimizer = torch.optim.Adam(self.student.parameters(), lr=cfg.learning_rate)
    core = self.student.core
    labels = {"teacher_mean": spec.action_dim, "teacher_log_std": spec.action_dim, "object_pos": spec.group(aux).shape[0]}
    self.storage = DistillStorage(spec, self.student.actor_groups, labels, cfg.horizon, cfg.seq_len,
                                  (core.layers, core.hidden) if core.lstm is not None else (0, 0), self.device,
                                  blocks=envs.blocks) if cfg.schedule == "buffer" else None
    self.generator = torch.Generator(device=self.device).manual_seed(seed)
    self.shuffle_generator = torch.Generator(device=self.device).manual_seed(seed + 1)
    self.stats = RolloutStats(spec.reward_terms, spec.num_objects, self.device)
    # [driver, (episodes, return, held successes)], summed on the device and read once per iteration
    self.driver_sums = torch.zeros(2, 3, dtype=torch.float64, device=self.device)
    self.iteration = 0
    self.reports_success = False  # whether the task reports success (known from its first step)
    if cfg.teacher_adr and teacher.adr and teacher.adr.get("increments", 0) > 0:
      envs.set_adr_level(teacher.adr["level"], teacher.adr["increments"])
    reset_obs = envs.reset()
    if cfg.student.model.obs_norm_warm_start:
      self.student.update_normalizers(reset_obs, self._reduce())
    self.obs = reset_obs
    n = spec.num_envs
    self.state = self.student.initial_state(n, self.device)
    self.teacher_state = self.teacher_policy.actor_core.initial_state(n, self.device)
    self.starts = torch.ones(n, dtype=torch.bool, device=self.device)
    self.driver = torch.zeros(n, dtype=torch.bool, device=self.device)  # [N] the teacher drives this episode
    k, steps = min(RECORD_ENVS, n), min(RECORD_STEPS, cfg.horizon)
    self.recorded = {"obs": {g: torch.zeros(steps, k, *spec.group(g).shape, dtype=spec.group(g).torch_dtype)
                             for g in self.student.actor_groups},
                     "starts": torch.zeros(steps, k, dtype=torch.bool)}

  def _reduce(self):
    return self.collective.sum if self.collective is not None else None

  def _draw(self, *shape: int, uniform: bool = False) -> torch.Tensor:
    """Random numbers for all learners' envs, sliced to this learner's (any split draws the same)."""
    n = self.envs.spec.num_envs
    draw = torch.rand if uniform else torch.randn
    x = draw((self.total_envs, *shape), generator=self.generator, device=self.device)
    return x[self.env_offset:self.env_offset + n]

  @torch.no_grad()
  def rollout(self) -> dict[str, float]:
    """H steps: the teacher labels, the driver of each episode acts; labels and the student's inputs go
    into the buffer. Returns the rollout's statistics."""
    cfg, envs, storage = self.cfg, self.envs, self.storage
    spec, aux = envs.spec, cfg.student.aux_group
    prob = cfg.teacher_prob(self.iteration)
    student_std = self.student.action_log_std().exp()
    teacher_log_std = self.teacher_policy.action_log_std()
    error_sum = torch.zeros((), dtype=torch.float64, device=self.device)
    action_error = torch.zeros((), dtype=torch.float64, device=self.device)  # ||mu_s - mu_t|| summed
    self.loss_sums, self.loss_count = torch.zeros(4, device=self.device), 0
    waited = 0.0
    for t in range(cfg.horizon):
      obs = self.obs
      pick = self._draw(uniform=True)
      noise = self._draw(spec.action_dim) if cfg.sample_actions else None
      teacher_mean, teacher_state, _ = self.teacher_policy.deploy_step(obs, self.teacher_state, self.starts)
      self.augmenter.reset(self.starts)
      seen = self.augmenter(obs) if self.augmenter.active else obs  # the student's inputs; the teacher's as rendered
      if t < len(self.recorded["starts"]):
        self._record(t, obs)
      target = obs[aux].reshape(spec.num_envs, -1).to(self.device, torch.float32)
      labels = {"teacher_mean": teacher_mean, "object_pos": target,
                "teacher_log_std": teacher_log_std.expand_as(teacher_mean)}
      self.student.set_backbone_training(self.iteration * cfg.horizon + t >= cfg.student.frozen_backbone_steps)
      if storage is None:
        student_std = self.student.action_log_std().detach().exp()  # DEXTRAH samples with the pre-step sigma
        student_mean, state, extra = self._step_update(seen, labels)
      else:
        student_mean, state, extra = self.student.deploy_step(seen, self.state, self.starts)
        storage.add(t, seen, self.state, self.starts, labels)
      error_sum += (extra[aux] - target).norm(dim=-1).sum()
      action_error += (student_mean - teacher_mean).norm(dim=-1).sum()
      self.driver = torch.where(self.starts, pick < prob, self.driver)
      by_teacher = self.driver.unsqueeze(-1)
      actions = torch.where(by_teacher, teacher_mean, student_mean)
      if noise is not None:
        actions = actions + noise * torch.where(by_teacher, teacher_log_std.exp(), student_std)
      if cfg.clip_actions > 0:
        actions = actions.clamp(-cfg.clip_actions, cfg.clip_actions)
      start = time.perf_counter()
      envs.send(actions)
      batch = envs.receive()
      waited += time.perf_counter() - start
      done = batch.done.to(self.device)
      self.stats.add(_on(batch, self.device), done)
      self._add_driver_stats(batch, done)
      self.obs, self.state, self.teacher_state, self.starts = batch.obs, state, teacher_state, done
    stats = self.stats.read(self._reduce())
    stats |= self._read_driver_stats()
    count = torch.tensor(float(cfg.horizon * spec.num_envs), dtype=torch.float64, device=self.device)
    if self.collective is not None:
      error_sum, count = self.collective.sum(error_sum), self.collective.sum(count)
      action_error = self.collective.sum(action_error)
    stats["distill/object_pos_error_cm"] = float(100.0 * error_sum / count)
    stats["distill/action_error"] = float(action_error / count)
    stats["distill/teacher_prob"] = prob
    stats["perf/receive_s"] = waited
    return stats

  def _record(self, t: int, obs: dict[str, torch.Tensor]) -> None:
    rec = self.recorded
    k = rec["starts"].shape[1]
    for g, buf in rec["obs"].items():
      buf[t].copy_(obs[g].reshape(-1, *buf.shape[2:])[:k])
    rec["starts"][t].copy_(self.starts.reshape(-1)[:k])

  @torch.enable_grad()
  def _step_update(self, obs: dict[str, torch.Tensor], labels: dict[str, torch.Tensor]):
    """DextrAH-RGB's update: the student acts on this step with grad, an Adam step on this step's loss, and
    its new LSTM state detached (1-step BPTT). Returns what `deploy_step` returns (before the step)."""
    student = self.student
    student.update_normalizers(obs, self._reduce())  # as rl_games' input normalization does in training
    x = student.features(obs)
    h, state = student.core(x, self.state, self.starts)
    mean, aux = student.heads(h, x)
    self._learn(mean, aux, labels)
    return mean.detach(), tuple(s.detach() for s in state), {self.cfg.student.aux_group: aux.detach()}

  def _learn(self, mean: torch.Tensor, aux: torch.Tensor, labels: dict[str, torch.Tensor]) -> None:
    """One optimizer step on the loss of `mean`, `aux` [..., D] against `labels`; the terms go into the sums."""
    cfg, student = self.cfg, self.student
    mean_loss, std_loss = action_terms(cfg, mean, student.action_log_std(), labels["teacher_mean"],
                                       labels["teacher_log_std"])
    action_loss = mean_loss + cfg.log_std_coef * std_loss
    aux_loss = (aux - labels["object_pos"]).norm(dim=-1).mean()
    loss = action_loss + cfg.aux_coef * aux_loss
    self.optimizer.zero_grad(set_to_none=True)
    loss.backward()
    if self.collective is not None:
      self.collective.average_gradients(student.parameters())
    nn.utils.clip_grad_norm_(student.parameters(), cfg.max_grad_norm)
    self.optimizer.step()
    self.loss_sums += torch.stack([action_loss.detach(), aux_loss.detach(), mean_loss.detach(), std_loss.detach()])
    self.loss_count += 1

  def _add_driver_stats(self, batch, done: torch.Tensor) -> None:
    self.reports_success = batch.success is not None
    held = (done & batch.episode_success.to(self.device)).double()
    ret = torch.where(done, batch.episode_return.to(self.device).double(), 0.0)
    ended = torch.stack([done.double(), ret, held], dim=-1)  # [N, 3]
    self.driver_sums.index_add_(0, self.driver.long(), ended)

  def _read_driver_stats(self) -> dict[str, float]:
    """Per driver: the mean return and held-success rate of the episodes it drove that ended."""
    sums = self.driver_sums if self.collective is None else self.collective.sum(self.driver_sums)
    rows = sums.tolist()
    self.driver_sums.zero_()
    out = {}
    for name, code in (("student", STUDENT), ("teacher", TEACHER)):
      episodes, ret, held = rows[code]
      if episodes > 0:
        out[f"distill/return_{name}"] = ret / episodes
        if self.reports_success:
          out[f"success/{name}"] = held / episodes
        out[f"distill/episodes_{name}"] = episodes
    return out

  def update(self) -> dict[str, float]:
    """Buffer schedule: epochs of mini-batches, the student's replayed sequences against the stored labels.
    Step schedule: nothing left to do (it updated at every step). Returns the mean loss terms."""
    cfg, student = self.cfg, self.student
    if self.storage is not None:
      self.loss_sums, self.loss_count = torch.zeros(4, device=self.device), 0
      for _ in range(cfg.epochs):
        for ids in self.storage.minibatch_envs(cfg.num_minibatches, self.shuffle_generator):
          batch = self.storage.sequences(ids)
          length, width = batch["starts"].shape
          flat = {g: x.flatten(0, 1) for g, x in batch["obs"].items()}  # all L * B frames through the encoders
          x = student.features(flat).view(length, width, -1)
          mean, aux = student.sequence(x, batch["state"], batch["starts"])
          self._learn(mean, aux, batch["labels"])
    action, aux, mean, std = (self.loss_sums / self.loss_count).tolist()
    return {"distill/action_loss": action, "distill/aux_loss": aux, "distill/mean_mse": mean,
            "distill/log_std_mse": std, "learning_rate": self.optimizer.param_groups[0]["lr"]}

  def iterate(self) -> dict[str, float]:
    """One rollout and one update; returns every logged scalar."""
    start = time.perf_counter()
    stats = self.rollout()
    collect = time.perf_counter() - start
    if self.storage is not None:
      self.student.update_normalizers(self.storage.obs, self._reduce())
    stats |= self.update()
    self.iteration += 1
    return stats | perf_stats(self, self.cfg.horizon, start, collect)

  # Checkpoints: a student checkpoint (`load_student` rebuilds its network from it alone).

  def state_dict(self) -> dict:
    env_state = self.envs.state_dict() if hasattr(self.envs, "state_dict") else None
    return {"kind": STUDENT_KIND, "version": CHECKPOINT_VERSION, "iteration": self.iteration, "task": self.task,
            "student": self.student.state_dict(), "optimizer": self.optimizer.state_dict(),
            "rng": _rng_state(self.generator), "shuffle_rng": self.shuffle_generator.get_state(),
            "augment": {"rng": self.augmenter.generator.get_state(), "color": self.augmenter.color.clone(),
                        "jitter": self.augmenter.jitter.clone()},
            "carry": {"obs": {g: x.clone() for g, x in self.obs.items()},
                      "state": tuple(x.clone() for x in self.state),
                      "teacher_state": tuple(x.clone() for x in self.teacher_state),
                      "starts": self.starts.clone(), "driver": self.driver.clone()},
            "recorded": {"obs": {g: x.clone() for g, x in self.recorded["obs"].items()},
                         "starts": self.recorded["starts"].clone()},
            "env": env_state, "spec": self.envs.spec.to_dict(), "groups": {"actor": self.student.actor_groups},
            "config": asdict(self.cfg),
            "teacher": {"path": str(self.teacher.path), "task": self.teacher.task, "groups": self.teacher.groups},
            "task_cfg": self.task_cfg}

  def save(self, path: Path) -> None:
    atomic_save(self.state_dict(), path)

  def load(self, path: Path) -> None:
    state = read_resume(path, self.envs.spec, versions=(CHECKPOINT_VERSION,), kind=STUDENT_KIND)
    # The default schedule changed from buffer to step: a resumed run must not switch it silently.
    saved = state["config"].get("schedule", "buffer")
    if saved != self.cfg.schedule:
      raise ValueError(f"--resume {path}: the checkpoint was trained with --distill.schedule {saved}; this run has "
                       f"--distill.schedule {self.cfg.schedule} (pass --distill.schedule {saved} to resume it)")
    self.student.load_state_dict(state["student"])
    self.optimizer.load_state_dict(state["optimizer"])
    self.iteration = restore_rng(state, self.generator, self.shuffle_generator)
    self.augmenter.generator.set_state(state["augment"]["rng"])
    # Env state and rollout carry belong to one process's envs: restored for a single learner only.
    if state["env"] is not None and hasattr(self.envs, "load_state_dict") and self.collective is None:
      self.envs.load_state_dict(state["env"])
      carry = state["carry"]
      self.obs = {g: x.to(self.device) for g, x in carry["obs"].items()}
      self.state = tuple(x.to(self.device) for x in carry["state"])
      self.teacher_state = tuple(x.to(self.device) for x in carry["teacher_state"])
      self.starts, self.driver = carry["starts"].to(self.device), carry["driver"].to(self.device)
      self.augmenter.color = state["augment"]["color"].to(self.device)
      self.augmenter.jitter = state["augment"]["jitter"].to(self.device)

"""`MujocoBatchSimulation`: mjlab's `Simulation` over classic MuJoCo, N worlds on a C++ thread pool (mjbatch).

The env, its managers, entities and terms see the same thing as with MuJoCo Warp: `sim.data.<field>` and
`sim.model.<field>` are [N, ...] torch tensors in Warp's layout and dtype (float32; rotation matrices
[..., 3, 3]). Each is a view of an mjbatch buffer, so a write through it reaches the world's MuJoCo data
at the next physics call, and every call refreshes what it computes:
- data: the fields in `DATA_FIELDS` only, the list the task's code was measured to touch (instrumented in
  `tests/test_mujoco_backend.py`); reading another one is an error that names it;
- model: a field mjlab expands for domain randomization (and the per-world object variants' fields) is
  mjbatch's per-world copy (`Batch.expand`); any other field reads the compiled model, broadcast over the
  worlds, and cannot be written.
`recompute_constants` runs `mj_setConst` on the worlds whose expanded fields changed since the last time.
The palm IK's Jacobian is `jac` (MuJoCo's `mj_jac` from `cdof` and `subtree_com`, batched in torch).
A world whose MuJoCo raised a warning since the last look (bad qpos / qvel / qacc, a full contact or
constraint arena: MuJoCo itself resets such a world's data) is reported by `bad_worlds`, for the env group
to reset and count (`sim/bad_world_resets`).

Not supported: cameras and ray casts (MuJoCo Warp renders from its own data; the Depth and RGB tasks stay on
`--env.backend warp`), CUDA devices (the data live in host memory), and variant objects whose geoms differ in
number between variants (a padded slot has no mesh in classic MuJoCo).
"""

from __future__ import annotations

import os

import mujoco
import numpy as np
import torch
from mjlab.entity.variants import VARIANT_DEPENDENT_FIELDS, build_variant_model
from mjlab.sim import SimulationCfg
from mjlab.utils.nan_guard import NanGuard

from disagg.sim.variants import HULL_BODY, check_variants, variant_bvh, with_hulls

DATA_FIELDS = ("qpos", "qvel", "qacc", "qacc_warmstart", "ctrl", "actuator_force", "xfrc_applied", "xpos",
               "xquat", "cvel", "subtree_com", "geom_xpos", "geom_xmat", "site_xpos", "site_xmat", "sensordata",
               "cdof")
"""The MjData fields kept as torch views: those mjlab's managers and entities, the grasp task's terms, the
oracle, the demo starts and the NaN check read or write (found by recording every field a Warp-backed env
reads over resets, DR, the scripted grasp and demo starts), and `cdof` for `jac`."""

_MATRIX_FIELDS = frozenset({"xmat", "geom_xmat", "site_xmat", "cam_xmat", "light_xmat", "ximat"})
"""Fields MjData holds as 9 numbers per frame and MuJoCo Warp as a 3x3 matrix."""

BAD_WARNINGS = tuple(int(w) for w in (mujoco.mjtWarning.mjWARN_INERTIA, mujoco.mjtWarning.mjWARN_CONTACTFULL,
                                      mujoco.mjtWarning.mjWARN_CNSTRFULL, mujoco.mjtWarning.mjWARN_BADQPOS,
                                      mujoco.mjtWarning.mjWARN_BADQVEL, mujoco.mjtWarning.mjWARN_BADQACC,
                                      mujoco.mjtWarning.mjWARN_BADCTRL))
"""MuJoCo warnings that mark a world as bad (all but the visual-geom buffer's)."""


def available_threads() -> int:
  """The CPU cores this process may use: its share under `disagg train`'s launcher (OMP_NUM_THREADS, which
  splits the machine's cores between the sim and learner ranks), else every core it may run on."""
  share = os.environ.get("OMP_NUM_THREADS", "")
  if share.isdigit() and int(share) > 0:
    return int(share)
  return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def _torch_dtype(array: np.ndarray) -> np.dtype | None:
  """The dtype to bind a field with: float32 for MuJoCo's float64 (as MuJoCo Warp), else its own."""
  return np.float32 if array.dtype == np.float64 else None


class _Fields:
  """Attribute access to [N, ...] tensors; a field not kept is an error that names it."""

  def __init__(self, kind: str, fields: dict[str, torch.Tensor], fallback=None, nworld: int = 0) -> None:
    object.__setattr__(self, "_kind", kind)
    object.__setattr__(self, "_fields", fields)
    object.__setattr__(self, "_fallback", fallback)
    object.__setattr__(self, "nworld", nworld)

  def __getattr__(self, name: str):
    if name.startswith("__"):
      raise AttributeError(name)
    if name in self._fields:
      return self._fields[name]
    if self._fallback is not None:
      value = self._fallback(name)
      if value is not None:
        return value
    raise AttributeError(f"sim.{self._kind}.{name}: not kept by --env.backend mujoco (it keeps "
                         f"{', '.join(sorted(self._fields))}); add it to disagg.sim.mujoco_batch.DATA_FIELDS")

  def __setattr__(self, name: str, value) -> None:
    raise AttributeError(f"sim.{self._kind}.{name} cannot be replaced; write into it: sim.{self._kind}.{name}[:] = ...")

  def clear_cache(self) -> None:
    """mjlab's bridge API; the views never go stale."""


class MujocoBatchSimulation:
  """mjlab's `Simulation`, for N worlds of classic MuJoCo stepped by `mjbatch.Batch` on `threads` threads."""

  def __init__(self, num_envs: int, cfg: SimulationCfg, model: mujoco.MjModel | None = None, device: str = "cpu",
               *, spec: mujoco.MjSpec | None = None, variant_info=None, threads: int = 0) -> None:
    import mjbatch  # an optional dependency: only this backend needs it

    if torch.device(device).type != "cpu":
      raise ValueError(f"--env.backend mujoco on device {device!r}: classic MuJoCo steps on the CPU; use "
                       "--device cpu (a learner on a GPU gets its data from sim ranks on CPU: --sims S)")
    if threads < 0:
      raise ValueError(f"--env.backend-threads {threads}: must be >= 1 (or 0 for every core this process may use)")
    self.cfg, self.device, self.num_envs = cfg, device, num_envs
    self.threads = min(threads or available_threads(), num_envs)
    self.use_cuda_graph = False
    import warp as wp
    self.wp_device = wp.get_device("cpu")  # mjlab's IK allocates scratch arrays on it
    self._default_model_fields: dict[str, torch.Tensor] = {}
    self._per_world_default_fields: set[str] = set()
    self._expanded_fields: set[str] = set()
    self._world_to_variant: dict[str, torch.Tensor] = {}
    self._sensor_context = None
    per_world: dict[str, np.ndarray] = {}
    if spec is not None and variant_info:
      result = build_variant_model(with_hulls(spec), num_envs, variant_info, configure_model=cfg.mujoco.apply)
      self._mj_model = result.mj_model
      hulls = mujoco.mj_name2id(self._mj_model, mujoco.mjtObj.mjOBJ_BODY, HULL_BODY)
      if hulls >= 0:
        self._mj_model.geom_contype[self._mj_model.geom_bodyid == hulls] = 0
        self._mj_model.geom_conaffinity[self._mj_model.geom_bodyid == hulls] = 0
      for name in (*VARIANT_DEPENDENT_FIELDS, "geom_dataid"):
        per_world[name] = getattr(result.wp_model, name).numpy().reshape(num_envs, *getattr(self._mj_model, name).shape)
      check_variants(self._mj_model, per_world["geom_dataid"])
      self._mj_model.bvh_aabb[:] = variant_bvh(self._mj_model, per_world)
      self._world_to_variant = {prefix.rstrip("/"): torch.as_tensor(w2v, dtype=torch.long)
                                for prefix, w2v in result.world_to_variant.items()}
    elif spec is not None:
      self._mj_model = spec.compile()
      cfg.mujoco.apply(self._mj_model)
    elif model is not None:
      cfg.mujoco.apply(model)
      self._mj_model = model
    else:
      raise ValueError("Either model or spec must be provided.")
    self._mj_data = mujoco.MjData(self._mj_model)
    mujoco.mj_forward(self._mj_model, self._mj_data)
    self.batch = mjbatch.Batch(self._mj_model, num_envs, self.threads)

    data = {name: self._bind(name) for name in DATA_FIELDS}
    self._data = _Fields("data", data, nworld=num_envs)
    self._model_fields: dict[str, torch.Tensor] = {}
    self._template_fields: dict[str, torch.Tensor] = {}
    self._model = _Fields("model", self._model_fields, fallback=self._template_field, nworld=num_envs)
    for name, values in per_world.items():
      field = self._expand(name)
      field[:] = torch.as_tensor(values).to(field.dtype)
      if name not in ("geom_dataid", "bvh_aabb"):
        self._default_model_fields[name] = self._model_fields[name].clone()
        self._per_world_default_fields.add(name)
    self._expanded_fields.update(per_world)
    self._warnings = torch.from_numpy(self.batch.bind("warning"))  # [N, mjNWARNING, 2] (last info, count)
    self._seen_warnings = self._warnings[:, list(BAD_WARNINGS), 1].clone()
    self._warned = torch.zeros(num_envs, dtype=torch.bool)
    self._const_inputs: dict[str, torch.Tensor] = {}
    self.set_const()
    self.batch.reset()  # mj_resetData, the pending writes, mj_forward: every bound field valid
    self.nan_guard = NanGuard(cfg.nan_guard, num_envs, self._mj_model)
    self._jac_chains: dict[int, torch.Tensor] = {}

  # mjlab's Simulation, as the env uses it.

  @property
  def mj_model(self) -> mujoco.MjModel:
    return self._mj_model

  @property
  def mj_data(self) -> mujoco.MjData:
    return self._mj_data

  @property
  def data(self):
    return self._data

  @property
  def model(self):
    return self._model

  @property
  def default_model_fields(self) -> dict[str, torch.Tensor]:
    return self._default_model_fields

  @property
  def expanded_fields(self) -> set[str]:
    return self._expanded_fields

  @property
  def per_world_default_fields(self) -> set[str]:
    return self._per_world_default_fields

  @property
  def world_to_variant(self) -> dict[str, torch.Tensor]:
    return self._world_to_variant

  def create_graph(self) -> None:
    """mjlab's graph capture: nothing to capture on the C engine."""

  def expand_model_fields(self, fields: tuple[str, ...]) -> None:
    missing = [f for f in fields if not hasattr(self._mj_model, f)]
    if missing:
      raise ValueError(f"Fields not found in model: {missing}")
    for name in fields:
      self._expand(name)
    self._expanded_fields.update(fields)

  def get_default_field(self, field: str) -> torch.Tensor:
    if field not in self._default_model_fields:
      if not hasattr(self._mj_model, field):
        raise ValueError(f"Field '{field}' not found in model")
      dtype = getattr(self.model, field).dtype
      self._default_model_fields[field] = torch.as_tensor(getattr(self._mj_model, field)).to(dtype).clone()
    return self._default_model_fields[field]

  def recompute_constants(self, level) -> None:
    """`mj_setConst` (mjbatch has no lighter variant) on the worlds whose expanded fields changed."""
    del level
    self.set_const(changed_only=True)

  def set_const(self, changed_only: bool = False) -> None:
    """`mj_setConst` on every world, or only on those whose expanded fields differ from the last run's."""
    inputs = {name: t for name, t in self._model_fields.items() if name in self._expanded_fields}
    worlds = None
    if changed_only and self._const_inputs.keys() == inputs.keys():
      changed = torch.zeros(self.num_envs, dtype=torch.bool)
      for name, t in inputs.items():
        changed |= (t != self._const_inputs[name]).reshape(self.num_envs, -1).any(1)
      if not bool(changed.any()):
        return
      worlds = changed.nonzero().squeeze(1).numpy().astype(np.int64)
    self.batch.set_const(worlds)
    self._const_inputs = {name: t.clone() for name, t in inputs.items()}

  def forward(self) -> None:
    self.batch.forward()
    self._note_warnings()

  def step(self) -> None:
    with self.nan_guard.watch(self.data):
      self.batch.step()
    self._note_warnings()

  def reset(self, env_ids: torch.Tensor | None = None) -> None:
    """mj_resetData (then mj_forward) of the worlds `env_ids` (all: None); it zeroes their warning counts."""
    if env_ids is None:
      self.batch.reset()
    elif len(env_ids):
      self.batch.reset(torch.as_tensor(env_ids).sort().values.numpy().astype(np.int64))
    self._seen_warnings.copy_(self._warnings[:, list(BAD_WARNINGS), 1])

  def set_sensor_context(self, ctx) -> None:
    raise ValueError("--env.backend mujoco: this scene has cameras or ray casts, which render through MuJoCo "
                     "Warp's data; run it with --env.backend warp (the State task runs on either)")

  def sense(self) -> None:
    """No cameras or ray casts on this backend (`set_sensor_context` refuses them)."""

  # What only this backend has.

  def bad_worlds(self) -> torch.Tensor:
    """[N] bool: the worlds whose MuJoCo warned (`BAD_WARNINGS`) in a step or forward since the last call
    (noted after each, as a reset of the world zeroes its counts); clears them."""
    bad = self._warned.clone()
    self._warned.zero_()
    return bad

  def _note_warnings(self) -> None:
    counts = self._warnings[:, list(BAD_WARNINGS), 1]
    self._warned |= (counts != self._seen_warnings).any(1)
    self._seen_warnings.copy_(counts)

  def jac(self, jacp: torch.Tensor, jacr: torch.Tensor, point: torch.Tensor, body: int) -> None:
    """MuJoCo's `mj_jac` for every world: the translational and rotational Jacobians [N, 3, nv] of `point`
    [N, 3] (world frame) on body `body`, from the data's `cdof` and `subtree_com`."""
    chain = self._jac_chains.get(body)
    if chain is None:
      chain = self._jac_chains[body] = self._dof_chain(body)
    cdof = self._data.cdof  # [N, nv, 6]: rotation, then translation about subtree_com[root]
    ang, lin = cdof[..., :3], cdof[..., 3:]
    offset = point - self._data.subtree_com[:, int(self._mj_model.body_rootid[body])]
    jacr.copy_((ang * chain[None, :, None]).transpose(1, 2))
    jacp.copy_(((lin + torch.cross(ang, offset[:, None, :].expand_as(ang), dim=-1)) * chain[None, :, None])
               .transpose(1, 2))

  # Private.

  def _bind(self, name: str) -> torch.Tensor:
    """A torch view of MjData field `name` for every world, in MuJoCo Warp's layout."""
    template = getattr(self._mj_data, name)
    view = torch.from_numpy(self.batch.bind(name, _torch_dtype(np.asarray(template))))
    if name in _MATRIX_FIELDS:
      view = view.view(self.num_envs, -1, 3, 3)
    return view

  def _expand(self, name: str) -> torch.Tensor:
    """The per-world copy of model field `name` (made on first use), as a torch view."""
    if name not in self._model_fields:
      template = np.asarray(getattr(self._mj_model, name))
      try:
        values = self.batch.expand(name, _torch_dtype(template))
      except ValueError:  # `set_const` expanded it already, in MuJoCo's own float64
        values = self.batch.expand(name)
      self._model_fields[name] = torch.from_numpy(values)
    return self._model_fields[name]

  def _template_field(self, name: str) -> torch.Tensor | None:
    """A model field no world changes: the compiled model's, broadcast over the worlds (read-only: a write
    into the broadcast is an error); made once."""
    if name not in self._template_fields:
      if not hasattr(self._mj_model, name):
        return None
      value = torch.as_tensor(np.array(getattr(self._mj_model, name)))
      if value.dtype == torch.float64:
        value = value.float()
      self._template_fields[name] = value.unsqueeze(0).expand(self.num_envs, *value.shape)
    return self._template_fields[name]

  def _dof_chain(self, body: int) -> torch.Tensor:
    """[nv] float: 1 at the dofs that move `body` (its own and its ancestors'), as `mj_jac` walks them."""
    m = self._mj_model
    while body > 0 and m.body_dofnum[body] == 0:
      body = int(m.body_parentid[body])
    chain = torch.zeros(m.nv)
    dof = int(m.body_dofadr[body] + m.body_dofnum[body] - 1) if body > 0 else -1
    while dof >= 0:
      chain[dof] = 1.0
      dof = int(m.dof_parentid[dof])
    return chain

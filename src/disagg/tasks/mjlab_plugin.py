"""The grasp tasks join mjlab's task registry once something imports that registry (`disagg.tasks`, mjlab's
`mjlab.tasks` entry point in pyproject, imports this module).

`import mjlab` loads every registered entry point, so registering here at once would make each process that
touches mjlab import `mjlab.tasks.registry`, and with it mjlab.rl, rsl_rl, tensordict, wandb and mjlab's own
tasks (onnx): about 40% of a `disagg` process's start-up, measured, which none of its commands need. The
tasks are registered instead right after `mjlab.tasks.registry` is first imported (mjlab's own `train`,
`play` and `list_envs` import it), or at once if it already was."""

from __future__ import annotations

import importlib.abc
import importlib.util
import sys

REGISTRY = "mjlab.tasks.registry"


def _register() -> None:
  from disagg.tasks.registry import register_with_mjlab

  register_with_mjlab()


class _RegisterAfterImport(importlib.abc.MetaPathFinder):
  """Finds `mjlab.tasks.registry` with the other finders and registers the tasks once it has executed."""

  def find_spec(self, name, path, target=None):
    if name != REGISTRY:
      return None
    sys.meta_path.remove(self)  # once, and the real finders below find the module
    spec = importlib.util.find_spec(name)
    execute = spec.loader.exec_module

    def exec_module(module) -> None:
      execute(module)
      _register()

    spec.loader.exec_module = exec_module
    return spec


if REGISTRY in sys.modules:
  _register()
else:  # a module runs once per process: one finder
  sys.meta_path.insert(0, _RegisterAfterImport())

"""A `disagg` process starts without what none of its commands need (mjlab's RL runner, rsl_rl, onnx), and
mjlab's own tooling still finds the grasp tasks in its registry."""

import subprocess
import sys

PROBE = """
import sys
import disagg.cli
from disagg.envs.factory import check_task
check_task("Disagg-Grasp-KukaAllegro-Depth")
check_task("Disagg-Toy-Memory")
print("loaded:", sorted(m for m in ("mjlab.rl", "mjlab.tasks.registry", "rsl_rl", "onnx", "wandb") if m in sys.modules))
from mjlab.tasks.registry import list_tasks
print("registered:", sorted(t for t in list_tasks() if t.startswith("Disagg-")))
"""


def test_disagg_starts_without_mjlabs_rl_stack_and_mjlab_still_lists_the_grasp_tasks():
  done = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, timeout=300)
  assert done.returncode == 0, done.stderr[-3000:]
  assert "loaded: []" in done.stdout, done.stdout
  assert ("registered: ['Disagg-Grasp-KukaAllegro-Depth', 'Disagg-Grasp-KukaAllegro-State', "
          "'Disagg-Grasp-KukaAllegro-StereoRGB']") in done.stdout, done.stdout

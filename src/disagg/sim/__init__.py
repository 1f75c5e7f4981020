"""The physics an env steps: MuJoCo Warp (mjlab's own `Simulation`) or classic MuJoCo on a thread pool
(`mujoco_batch.MujocoBatchSimulation`), chosen by name (`backends.BACKENDS`)."""

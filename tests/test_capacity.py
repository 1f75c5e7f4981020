"""The capacity plan's arithmetic on synthetic figures (DP against splits, fixed against per-env costs, what a
GPU holds beyond the figures, only topologies the runtime forms as the best), the measurement's bookkeeping
(repeats, lines, Warp arrays, send buffers), and the max-envs search, which stops cleanly at a memory cap."""

import dataclasses
import math

import pytest

from disagg.capacity import Figures, Node, learner_costs, plan, render, row
from disagg.capacity import measure
from disagg.capacity.measure import in_child, line, send_buffer_bytes, spec_to_json
from disagg.capacity.warp_bytes import simulator_warp_bytes, warp_array_bytes
from disagg.capacity.plan import MIB, GpuCosts, formed, gpu_costs
from disagg.capacity.search import largest_that_fits
from disagg.envs.spec import EnvSpec, ObsSpec

MB, GB = 1e6, 1e9


def figures(**kw) -> Figures:
  base = dict(task="T", resolution="160x120", model="m", horizon=16, sim_fixed_bytes=1 * GB,
              sim_bytes_per_env=10 * MB, learner_fixed_bytes=1 * GB, storage_bytes_per_env=1 * MB,
              minibatch_fixed_bytes=1 * GB, minibatch_bytes_per_env=100 * MB, sim_steps_per_s=1000.0,
              infer_steps_per_s=4000.0, update_steps_per_s=2000.0)
  return Figures(**(base | kw))


NODE = Node(gpus=4, memory_bytes=48 * GB)
BARE = GpuCosts.none()
"""The figures alone: the arithmetic tests below count nothing beyond them."""


def by_name(rows):
  return {r.name: r for r in rows}


def test_a_per_env_mini_batch_peak_favours_data_parallel():
  """4 mini-batches: a learner pays 1 + 100 / 4 MB per env, so one learner GPU holds fewer envs than 4 DP GPUs."""
  rows = by_name(plan(figures(), NODE, num_minibatches=4, costs=BARE))
  assert rows["DP"].envs == 4 * ((48 - 3) * 1000 // 36)  # per GPU: 45 GB / (10 + 26) MB
  assert rows["3+1"].envs == (48 - 2) * 1000 // 26 // 3 * 3  # the same envs on every sim
  assert rows["3+1"].limit == "learner GPUs"
  assert rows["2+2"].envs == 2 * ((48 - 2) * 1000 // 26) // 2 * 2
  assert rows["DP"].best and sum(r.best for r in rows.values()) == 1


def test_a_fixed_mini_batch_peak_is_paid_once_by_a_split():
  """2560 samples = 160 envs per mini-batch: a 16 GB peak every DP GPU pays; the split's sims limit it."""
  rows = by_name(plan(figures(), NODE, minibatch_samples=16 * 160, costs=BARE))
  per_gpu = (48 - 1 - 2 - 16) * 1000 // 11
  assert rows["DP"].envs == 4 * (per_gpu - per_gpu % 160)  # whole mini-batches on every learner
  on_sims = 3 * ((48 - 1) * 1000 // 10)
  assert rows["3+1"].envs == on_sims - on_sims % 480  # and the same envs on every sim
  assert rows["3+1"].limit == "sim GPUs" and rows["3+1"].best
  assert rows["3+1"].envs > rows["DP"].envs


def test_costs_follow_the_mini_batch_mode():
  fig = figures()
  assert learner_costs(fig, 4, None) == (2 * GB, 26 * MB, 4)
  assert learner_costs(fig, None, 16 * 160) == (18 * GB, 1 * MB, 160)


def test_fixed_costs_beyond_a_gpu_leave_data_parallel_empty_and_a_split_standing():
  rows = by_name(plan(figures(minibatch_fixed_bytes=46 * GB), NODE, num_minibatches=1, costs=BARE))
  assert rows["DP"].envs == 0 and "fixed costs" in rows["DP"].limit
  assert rows["3+1"].envs == 9  # 1 GB left for 101 MB envs: 9, and the 3 sims' 3 each
  assert rows["1+3"].envs == 27  # the most, but one sim cannot serve three learners: not the best
  assert not rows["1+3"].best and "cannot be shared evenly by 3 learners" in rows["1+3"].refused
  assert rows["2+2"].envs == 18 and rows["2+2"].best


def test_only_a_topology_the_runtime_forms_is_marked_best():
  """However many envs an unformed split would hold, the best is one whose flags the runtime accepts."""
  for fig, kw in ((figures(minibatch_fixed_bytes=46 * GB), dict(num_minibatches=1, costs=BARE)),
                  (figures(minibatch_fixed_bytes=30 * GB), dict(num_minibatches=1)),
                  (figures(), dict(num_minibatches=4)), (figures(sim_bytes_per_env=100 * MB), dict(minibatch_samples=2560))):
    rows = plan(fig, NODE, **kw)
    best = [r for r in rows if r.best]
    assert len(best) == 1 and best[0].flags and not best[0].refused
    assert all(bool(r.flags) != bool(r.refused) for r in rows)
  assert formed(NODE, 3, 1) == ("--sims 3 --learners 1", "")
  assert formed(Node(gpus=4, nodes=2), 2, 2) == ("--sims 1 --learners 4", "")
  assert formed(NODE, 0, 4) == ("--learners 4", "")
  assert formed(NODE, 1, 2)[0] == ""


def test_rates_and_nodes():
  two = Node(gpus=4, memory_bytes=48 * GB, nodes=2)
  one = by_name(plan(figures(), NODE, num_minibatches=4, costs=BARE))
  both = by_name(plan(figures(), two, num_minibatches=4, costs=BARE))
  assert one["DP"].steps_per_s == pytest.approx(4 / (1 / 1000 + 1 / 4000 + 1 / 2000))
  # 3 sims step 3000/s, faster than one learner infers (4000/s is not the limit), then the update waits
  assert one["3+1"].steps_per_s == pytest.approx(1 / (1 / 3000 + 1 / 2000))
  assert both["3+1"].envs == 2 * one["3+1"].envs and both["DP"].steps_per_s == pytest.approx(2 * one["DP"].steps_per_s)


def test_flags_form_the_topologies_the_runtime_has():
  rows = by_name(plan(figures(), NODE, num_minibatches=4, costs=BARE))
  assert rows["2+1"].flags == f"--sims 2 --learners 1 --num-envs {rows['2+1'].envs // 2}"
  assert rows["2+2"].flags.startswith("--sims 1 --learners 2")
  assert rows["1+2"].flags == "" and rows["1+2"].refused  # one sim would serve two learners
  assert len(rows) == 1 + 6  # DP and every S + L <= 4


def costs(**kw) -> GpuCosts:
  return dataclasses.replace(BARE, **kw)


def test_every_gpu_pays_a_cuda_context_and_keeps_its_headroom():
  rows = by_name(plan(figures(), NODE, num_minibatches=4, costs=costs(cuda_context_mib=500, headroom=0.1)))
  usable = 48 * GB * (1 - 0.1)
  assert rows["DP"].envs == 4 * math.floor((usable - 3 * GB - 500 * MIB) / (36 * MB))
  on_learner = math.floor((usable - 2 * GB - 500 * MIB) / (26 * MB))
  assert rows["3+1"].envs == on_learner - on_learner % 3
  assert rows["DP"].envs < by_name(plan(figures(), NODE, num_minibatches=4, costs=BARE))["DP"].envs


def test_nccl_buffers_are_paid_per_peer_a_rank_talks_to():
  """A sim talks to its learner, a learner to its sims and, beside other learners, its ring's two neighbours."""
  fig, c = figures(), costs(nccl_channel_mib=12, nccl_channels=2)
  per_peer = 24 * MIB
  assert gpu_costs(fig, c, "sim")[0] == 1 * GB + per_peer
  assert gpu_costs(fig, c, "learner", 2 * GB, 26 * MB, sims_served=3, learners=1)[0] == 2 * GB + 3 * per_peer
  assert gpu_costs(fig, c, "learner", 2 * GB, 26 * MB, sims_served=1, learners=2)[0] == 2 * GB + 2 * per_peer
  assert gpu_costs(fig, c, "dp", 2 * GB, 26 * MB, learners=1) == (3 * GB, 36 * MB)  # alone: no NCCL
  assert gpu_costs(fig, c, "dp", 2 * GB, 26 * MB, learners=4)[0] == 3 * GB + 2 * per_peer


def test_allocator_reserve_scales_torch_bytes_unless_a_gpu_measured_it():
  c = costs(allocator_reserve=0.1)
  cpu, gpu = figures(), figures(device_kind="cuda", learner_reserve=0.25)
  assert gpu_costs(cpu, c, "learner", 2 * GB, 26 * MB) == pytest.approx((2.2 * GB, 28.6 * MB))
  assert gpu_costs(cpu, c, "sim") == pytest.approx((1.1 * GB, 11 * MB))
  assert gpu_costs(gpu, c, "learner", 2 * GB, 26 * MB) == pytest.approx((2.5 * GB, 32.5 * MB))  # measured: 25%
  assert gpu_costs(gpu, c, "sim") == pytest.approx((1 * GB, 10 * MB))  # cudaMemGetInfo already saw its reserve


def test_sims_pay_their_send_buffers_and_never_less_than_their_warp_arrays():
  fig = figures(send_fixed_bytes=4096, send_bytes_per_env=40_000, sim_warp_bytes_per_env=20 * MB)
  assert gpu_costs(fig, BARE, "sim") == (1 * GB + 4096, 20 * MB + 40_000)
  assert gpu_costs(fig, BARE, "dp", 2 * GB, 26 * MB) == (3 * GB, 46 * MB)  # colocated: nothing is sent
  assert gpu_costs(figures(sim_warp_bytes_per_env=2 * MB), BARE, "sim") == (1 * GB, 10 * MB)


def test_the_printout_says_where_the_figures_were_measured_and_every_term():
  fig = figures(device="cpu (x86_64, 2 cores)", method="peak RSS", sim_bytes_per_env_repeats=[9 * MB, 11 * MB],
                sim_world_counts=[4, 16, 64])
  text = render(plan(fig, NODE, num_minibatches=4), fig, NODE, "4 mini-batches")
  assert "figures measured on cpu (x86_64, 2 cores) (peak RSS): CPU bytes stand in for GPU bytes" in text
  assert "(repeats 8.583-10.490) over 4, 16, 64 worlds" in text
  assert "CUDA context 500 MiB per process, NCCL 12 MiB x 2 channels per peer" in text
  assert "allocator reserve 10% of torch's bytes (an estimate), headroom 10% of each GPU" in text
  assert "| 1+2 | 1 | 2 |" in text and "not formed: 1 sim GPUs cannot be shared evenly by 2 learners" in text
  gpu = dataclasses.replace(fig, device_kind="cuda", learner_reserve=0.07)
  text = render(plan(gpu, NODE, num_minibatches=4), gpu, NODE, "")
  assert "bytes a GPU counted" in text and "allocator reserve 7% measured" in text


def test_lines_and_send_buffers():
  assert line([4, 16, 64], [10 + 2 * n for n in (4, 16, 64)]) == pytest.approx((10, 2))
  spec = spec_to_json(EnvSpec(obs=(ObsSpec("proprio", (8,), "float32"), ObsSpec("depth", (1, 6, 8), "uint16")),
                              action_dim=3, num_envs=1, episode_length=8))
  fixed, per_env = send_buffer_bytes(spec)
  for n in (8, 64):  # whole 8-byte words per field: exact at multiples of 8 envs
    from disagg.runtime import wire

    whole = measure.spec_from_json(spec, n)
    assert fixed + per_env * n == pytest.approx(wire.step_layout(whole).nbytes + wire.action_layout(whole).nbytes,
                                                abs=8 * 16)
  assert per_env >= 8 * 4 + 6 * 8 * 2 + 3 * 4  # proprio, depth and actions at least


def test_the_sim_figures_are_medians_of_rounds_of_fresh_processes(monkeypatch):
  """Three rounds over 4, 16, 64 worlds whose slopes are 1, 3 and 2 MB per world: the median is 2, every
  repeat is kept; the Warp arrays' slope likewise; the learner's children are asked for as before."""
  from disagg.rl import ModelCfg, PPOCfg

  spec = spec_to_json(EnvSpec(obs=(ObsSpec("proprio", (8,), "float32"),), action_dim=2, num_envs=1, episode_length=8))
  calls = []

  def child(args, **_):
    calls.append(args)
    if args["kind"] == "sim":
      slope = (1, 3, 2)[(len(calls) - 1) // 3] * MB
      n = args["envs"]
      return {"bytes": GB + slope * n, "warp_bytes": {"all": 5 * MB + slope / 10 * n}, "env_steps_per_s": 100.0 * n,
              "spec": spec, "method": "peak RSS"}
    b = args["minibatch_envs"]
    return {"weights_bytes": 3 * MB, "storage_bytes": 7 * MB * args["envs"], "envs": args["envs"],
            "minibatch_peak_bytes": GB + 50 * MB * b, "act_s": 0.5, "update_step_s": 0.25, "method": "peak RSS"}

  monkeypatch.setattr(measure, "in_child", child)
  fig = measure.measure_figures("T", "80x60", ModelCfg(), PPOCfg(), "cpu", sim_envs=(4, 16, 64), sim_repeats=3,
                                log=lambda _: None)
  assert [a["envs"] for a in calls if a["kind"] == "sim"] == [4, 16, 64] * 3
  assert fig.sim_bytes_per_env == pytest.approx(2 * MB) and fig.sim_fixed_bytes == pytest.approx(GB)
  assert fig.sim_bytes_per_env_repeats == pytest.approx([1 * MB, 3 * MB, 2 * MB])
  assert fig.sim_warp_bytes_per_env == pytest.approx(0.2 * MB) and len(fig.sim_warp_bytes_per_env_repeats) == 3
  assert fig.sim_world_counts == [4, 16, 64] and fig.sim_steps_per_s == 6400.0
  assert fig.minibatch_bytes_per_env == pytest.approx(50 * MB) and fig.storage_bytes_per_env == 7 * MB
  assert fig.device_kind == "cpu" and fig.learner_reserve is None
  assert (fig.send_fixed_bytes, fig.send_bytes_per_env) == send_buffer_bytes(spec)
  assert Figures.from_json(fig.to_json()) == fig


def test_warp_array_bytes_counts_each_array_once():
  import warp as wp

  @dataclasses.dataclass
  class Inner:
    a: object
    b: object

  @dataclasses.dataclass
  class Outer:
    x: object
    inner: object
    many: tuple
    again: object = None

  a, b, c = (wp.zeros(100, dtype=wp.float32, device="cpu"), wp.zeros((10, 3), dtype=wp.int32, device="cpu"),
             wp.zeros(8, dtype=wp.float64, device="cpu"))
  outer = Outer(x=a, inner=Inner(a=a, b=b), many=(c, b))
  outer.again = outer  # a cycle, as Data's compact_d_full may hold
  assert warp_array_bytes(outer) == 400 + 120 + 64
  assert warp_array_bytes(outer, Inner(a=c, b=None)) == 584


def test_the_simulators_warp_arrays_are_counted_from_its_model_data_and_renderer(envs):
  from types import SimpleNamespace

  got = simulator_warp_bytes(SimpleNamespace(env=envs("Disagg-Grasp-KukaAllegro-Depth", 4)))
  assert set(got) == {"model", "data", "render", "all"} and min(got.values()) > 0
  assert got["render"] >= 4 * 80 * 60 * 4  # a float depth image per world at least
  assert max(got["model"], got["data"], got["render"]) < got["all"] <= got["model"] + got["data"] + got["render"]
  assert simulator_warp_bytes(SimpleNamespace()) == {}


@pytest.mark.parametrize("make, match", [
  (lambda: Node(gpus=0), "--gpus 0: must be >= 1"),
  (lambda: Node(memory_bytes=0), "--gpu-memory 0 GB: must be > 0"),
  (lambda: Node(nodes=0), "--nodes 0"),
  (lambda: row(figures(), NODE, 3, 2, num_minibatches=4), "3 sims \\+ 2 learners: cannot be formed on a node of 4"),
  (lambda: row(figures(), NODE, 0, 5, num_minibatches=4), "cannot be formed"),
  (lambda: plan(figures(), NODE, num_minibatches=4, minibatch_samples=16), "give exactly one"),
  (lambda: plan(figures(), NODE, minibatch_samples=20), "minibatch-samples 20: must be a positive multiple"),
  (lambda: plan(figures(sim_bytes_per_env=0), NODE, num_minibatches=4), "sim_bytes_per_env 0"),
  (lambda: GpuCosts(headroom=1.0), "--overheads.headroom 1.0: must be < 1"),
  (lambda: GpuCosts(cuda_context_mib=-1), "--overheads.cuda-context-mib -1: must be >= 0"),
  (lambda: measure.measure_figures("T", None, None, None, "cpu", sim_envs=(16, 4)), "sim envs 16 4: need two or more"),
  (lambda: measure.measure_figures("T", None, None, None, "cpu", sim_repeats=0), "sim repeats 0"),
])
def test_bad_input_is_refused_with_the_value_named(make, match):
  with pytest.raises(ValueError, match=match):
    make()


def test_figures_round_trip_through_json_and_refuse_another_version():
  fig = figures()
  assert Figures.from_json(fig.to_json()) == fig
  with pytest.raises(ValueError, match="version 0"):
    Figures.from_json(fig.to_json() | {"version": 0})


def test_the_search_brackets_the_largest_count_that_fits():
  low, high, tries = largest_that_fits(lambda n: n <= 1000, start=64, precision=0.05)
  assert [n for n, _ in tries[:5]] == [64, 128, 256, 512, 1024]
  assert low <= 1000 < high and high - low <= 0.05 * low
  assert all(ok == (n <= 1000) for n, ok in tries)
  assert largest_that_fits(lambda n: False, start=8)[:2] == (0, 1)
  assert largest_that_fits(lambda n: True, start=8, limit=100)[:2] == (64, None)


def test_a_learner_past_its_memory_cap_reports_out_of_memory_and_the_caller_goes_on():
  """Two fresh processes: 64 envs of a small model fit in 256 MB beyond the imports; 4,096 do not (their
  uint16 depth alone is 4,096 x 16 x 60 x 80 x 2 bytes = 629 MB)."""
  spec = spec_to_json(EnvSpec(obs=(ObsSpec("proprio", (8,), "float32"), ObsSpec("depth", (1, 60, 80), "uint16")),
                              action_dim=2, num_envs=1, episode_length=8))
  model = dict(conv_channels=[8, 16], actor_rnn_hidden=32, actor_rnn_layers=1, actor_mlp=[32], critic_rnn_hidden=32,
               critic_mlp=[32])

  def run(envs):
    return in_child(dict(kind="learner", layout="ours", spec=spec, model=model, envs=envs, device="cpu", horizon=16,
                         seq_len=16, minibatch_envs=envs // 4), memory_cap=256 * 2 ** 20)

  assert run(64)["storage_bytes"] > 64 * 16 * 60 * 80 * 2
  failed = run(4096)
  assert failed["out_of_memory"] and failed["error"]


@pytest.fixture(scope="module")
def scene_figures():
  """The State task's figures for its grasp scene and for the bin-packing scene of 3 objects, measured as
  `disagg plan` does but with the sims in this process (1 and 2 worlds, one step) and the learners made up
  (their side does not depend on the scene); returns both and every child's arguments."""
  from disagg.rl import ModelCfg, PPOCfg

  calls = []

  def child(args, **_):
    calls.append(args)
    if args["kind"] == "sim":
      return measure.run_sim(**{k: v for k, v in args.items() if k != "kind"})
    return {"weights_bytes": 3 * MB, "storage_bytes": 7 * MB * args["envs"], "envs": args["envs"],
            "minibatch_peak_bytes": GB + 50 * MB * args["minibatch_envs"], "act_s": 0.5, "update_step_s": 0.25,
            "method": "made up"}

  with pytest.MonkeyPatch.context() as patch:
    patch.setattr(measure, "in_child", child)
    out = {scene: measure.measure_figures("Disagg-Grasp-KukaAllegro-State", None, ModelCfg(), PPOCfg(), "cpu",
                                          sim_envs=(1, 2), sim_steps=1, warmup=0, sim_repeats=1, log=lambda _: None,
                                          scene=scene, objects=objects)
           for scene, objects in (("grasp", 1), ("binpack", 3))}
  return out, calls


def test_the_bin_packing_scene_costs_its_sims_more_per_world_and_the_figures_say_which(scene_figures):
  figs, calls = scene_figures
  grasp, binpack = figs["grasp"], figs["binpack"]
  assert [(a["scene"], a["objects"], a["envs"]) for a in calls if a["kind"] == "sim"] == [
    ("grasp", 1, 1), ("grasp", 1, 2), ("binpack", 3, 1), ("binpack", 3, 2)]
  assert (grasp.scene, grasp.objects, binpack.scene, binpack.objects) == ("grasp", 1, "binpack", 3)
  # 3 objects' bodies, and their contacts and constraint rows (10 and 48 per object) in every world's Data
  assert binpack.sim_warp_bytes_per_env > grasp.sim_warp_bytes_per_env > 0
  assert binpack.sim_world_bytes >= binpack.sim_warp_bytes_per_env
  assert binpack.storage_bytes_per_env == grasp.storage_bytes_per_env  # the learner's env is the task's either way
  assert Figures.from_json(binpack.to_json()) == binpack
  # (in one process the resident memory's slope is not the scene's: the plan's own children measure that)
  assert " in the bin-packing scene: 3 objects and a bin per world" in render([], binpack, NODE, "").splitlines()[0]


def test_cpu_sims_free_every_gpu_to_learn_and_bound_the_rollout_by_their_rate():
  """Sims on CPU cores (classic MuJoCo) hold no GPU bytes: with 8 of them every GPU learns, each holding what
  a learner GPU of a split holds; their summed rate bounds the rollout when it is below the learners'."""
  from disagg.capacity.plan import CpuSims

  fig = figures(task="Disagg-Grasp-KukaAllegro-State")
  rows = by_name(plan(fig, NODE, num_minibatches=4, costs=BARE, cpu=CpuSims(8, 500.0)))
  assert rows["8cpu+4"].envs > rows["DP"].envs
  assert 0 <= 2 * rows["2+2"].envs - rows["8cpu+4"].envs < 8  # 4 learner GPUs, rounded to whole sims
  assert rows["8cpu+1"].steps_per_s == pytest.approx(1 / (1 / 4000 + 1 / 2000))  # 8 x 500 = the inference rate
  assert rows["8cpu+4"].best and rows["8cpu+3"].refused  # 8 sims split over 3 learners unevenly
  assert "--sims 2 --learners 4 --sim-devices cpu cpu" in rows["8cpu+4"].flags
  assert rows["8cpu+4"].flags.endswith(f"--env.backend mujoco --num-envs {rows['8cpu+4'].envs // 8}")
  slow = by_name(plan(fig, NODE, num_minibatches=4, costs=BARE, cpu=CpuSims(2, 100.0)))
  assert slow["2cpu+2"].steps_per_s == pytest.approx(1 / (1 / 200 + 1 / 4000))
  depth = by_name(plan(figures(task="Disagg-Grasp-KukaAllegro-Depth"), NODE, num_minibatches=4, costs=BARE,
                       cpu=CpuSims(8, 500.0)))
  assert "runs Disagg-Grasp-KukaAllegro-State, not Disagg-Grasp-KukaAllegro-Depth" in depth["8cpu+4"].refused
  assert not depth["8cpu+4"].best
  with pytest.raises(ValueError, match="--cpu-sim-steps-per-s 0: must be > 0 with --cpu-sims"):
    CpuSims(4, 0.0)

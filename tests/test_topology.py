"""Ranks -> roles and devices."""

import pytest

from disagg.runtime.topology import TopologyCfg, backend, placement


def test_disaggregated_node_layout():
  cfg = TopologyCfg(sims=3, learners=1)
  roles = [placement(r, 4, cfg, num_gpus=4) for r in range(4)]
  assert [p.role for p in roles] == ["learner", "sim", "sim", "sim"]
  assert roles[0].sim_ranks == (1, 2, 3) and all(p.learner_rank == 0 for p in roles)
  assert roles[0].device == "cuda:3", "the last GPU learns"
  assert [p.device for p in roles[1:]] == ["cuda:0", "cuda:1", "cuda:2"]


def test_multi_node_form_groups_sims_under_each_learner():
  cfg = TopologyCfg(sims=2, learners=2)
  roles = [placement(r, 6, cfg, num_gpus=0) for r in range(6)]
  assert [p.role for p in roles] == ["learner", "sim", "sim", "learner", "sim", "sim"]
  assert roles[3].sim_ranks == (4, 5) and roles[5].learner_rank == 3
  assert roles[0].learner_ranks == (0, 3)
  assert all(p.device == "cpu" for p in roles)


def test_colocated_data_parallel():
  cfg = TopologyCfg(sims=0, learners=2)
  assert cfg.world_size == 2
  assert [placement(r, 2, cfg).role for r in range(2)] == ["colocated", "colocated"]


def test_explicit_devices_and_backend():
  cfg = TopologyCfg(sims=2, sim_devices=("cuda:0", "cuda:0"), learner_devices=("cuda:1",))
  assert [placement(r, 3, cfg, 2).device for r in range(3)] == ["cuda:1", "cuda:0", "cuda:0"]
  assert backend(["cuda:0", "cuda:1"]) == "nccl" and backend(["cuda:0", "cpu"]) == "gloo"


def test_bad_topologies_are_refused():
  with pytest.raises(ValueError, match="world size 3: --sims 3 --learners 1 needs 4 ranks"):
    placement(0, 3, TopologyCfg(sims=3))
  with pytest.raises(ValueError, match="--sim-devices"):
    placement(0, 3, TopologyCfg(sims=2, sim_devices=("cpu",)))
  with pytest.raises(ValueError, match="--sims -1"):
    TopologyCfg(sims=-1)

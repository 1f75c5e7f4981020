"""Capacity: what one env costs on each side, and how many envs each topology holds on a node."""

from disagg.capacity.plan import Figures, Node, Row, learner_costs, plan, render, row

__all__ = ["Figures", "Node", "Row", "learner_costs", "plan", "render", "row"]

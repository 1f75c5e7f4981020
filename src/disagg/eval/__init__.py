"""Evaluation: play, eval (success figures at an ADR level), frames and videos (benchmarks and protocols join here)."""

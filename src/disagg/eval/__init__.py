"""Evaluation: play, frames and videos (metrics, benchmarks and protocols join here)."""

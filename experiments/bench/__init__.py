"""Benchmarks: scripts that print figures (codec, core step, metrics, swarm)."""

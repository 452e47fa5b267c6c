"""Benchmarks and diagnostics (not user commands): python -m experiments.tools.<name>."""

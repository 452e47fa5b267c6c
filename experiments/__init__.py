"""Configs and command-line entry points (thin: parse -> Config -> epd_jax functions)."""

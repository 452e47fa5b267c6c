"""Scene records for the train/sampler/checkpoint tests, built from the parity scenes S1/S2
(REFERENCE fixtures in shared/data/parity) by ``epd_jax.parity.parity_record``; the folder comes
from ``conftest.shared_path``, which fails (not skips) in CI when the shared data is missing."""

from __future__ import annotations

from conftest import shared_path

from epd_jax import parity


def parity_record(name: str, max_agents: int | None = None, max_map: int | None = None) -> dict:
    """The parity scene ``name`` ("S1"/"S2") as a scene record, optionally truncated."""
    return parity.parity_record(name, max_agents, max_map, folder=shared_path("data", "parity"))

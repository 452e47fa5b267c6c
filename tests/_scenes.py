"""Scene records for the train/sampler/checkpoint tests, built from the parity scenes S1/S2
(REFERENCE fixtures in shared/data/parity) by ``epd_jax.parity.parity_record``; the folder comes
from ``conftest.shared_path``, which fails (not skips) in CI when the shared data is missing."""

from __future__ import annotations

from conftest import shared_path

from epd_jax import parity


def parity_record(name: str, max_agents: int | None = None, max_map: int | None = None) -> dict:
    """The parity scene ``name`` ("S1"/"S2") as a scene record, optionally truncated."""
    return parity.parity_record(name, max_agents, max_map, folder=shared_path("data", "parity"))


def fields_with_inputs(records, model_cfg=None, *, monitor: bool = False, frames: bool = True):
    """A host batch for the compiled builders (``features.stack_fields``: the record fields they
    read) that also carries the model inputs they build from them (``features.host_inputs``), so
    tests can check outputs against the inputs. The builders ignore the extra keys."""
    from epd_jax import features
    from epd_jax.config import ModelConfig

    fields = features.stack_fields(records, monitor=monitor, frames=frames)
    return {**fields, **features.host_inputs(fields, model_cfg or ModelConfig()).to_dict()}

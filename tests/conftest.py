"""Shared test fixtures: the ../shared folder, strict numerics."""

from __future__ import annotations

import os
import pathlib

import jax
import pytest

jax.config.update("jax_numpy_rank_promotion", "raise")

REPO = pathlib.Path(__file__).resolve().parents[1]
SHARED = pathlib.Path(os.environ.get("EPD_SHARED", REPO.parent / "shared"))


def shared_path(*parts: str) -> pathlib.Path:
    """Path under ../shared; fails (not skips) in CI when it is missing, skips elsewhere."""
    p = SHARED.joinpath(*parts)
    if not p.exists():
        msg = f"shared data missing: {p}"
        if os.environ.get("CI"):
            pytest.fail(msg)
        pytest.skip(msg)
    return p


@pytest.fixture
def shared():
    return shared_path

"""Shared test fixtures: the ../shared folder, strict numerics."""

from __future__ import annotations

import os
import pathlib
import shutil
import tempfile

# Compile time, not run time, dominates most of this suite (small shapes, few calls per compile).
# LLVM's backend optimisation level 1 cuts XLA:CPU compile times by a third (the smoke model's
# train step: 24 s -> 16 s) at the default level's run time (metric scoring: 13.7 s both; level 0
# compiles in 11 s but runs the metric tests 5-10x slower). Values are unaffected: three train steps
# and a sampler call of the smoke model gave bitwise identical arrays at levels 1 and 2 (XLA:CPU
# enables no fast-math reassociation; the matmuls are library calls). Timings are benchmarks, never
# asserted. Set before jax is imported; subprocess tests inherit it; an explicit level in
# XLA_FLAGS is kept.
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=1"
    ).strip()

# One persistent compilation cache per test session, in a fresh temporary folder (nothing from an
# earlier session or from the user's own cache is used): the same program compiled by several
# tests, or by the subprocesses of the README test, compiles once. Set before jax is imported.
_SESSION_CACHE = None
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _SESSION_CACHE = tempfile.mkdtemp(prefix="epd-jax-test-xla-")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _SESSION_CACHE
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.3")
os.environ.setdefault("EPD_JAX_CACHE_DIR", os.environ["JAX_COMPILATION_CACHE_DIR"])

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_numpy_rank_promotion", "raise")


def pytest_unconfigure(config):
    if _SESSION_CACHE is not None:
        shutil.rmtree(_SESSION_CACHE, ignore_errors=True)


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

"""Timing helpers shared by the benchmarks and the sweep: a compile counter, a median timer and
the machine's matmul rate (so timings can be read against how fast the host was at the time)."""

from __future__ import annotations

import contextlib
import statistics
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
from jax._src import dispatch


@contextlib.contextmanager
def count_backend_compiles():
    """Counts XLA backend compilations inside the ``with`` block: yields a one-element list."""
    counter = [0]
    active = [True]

    def listener(event: str, duration: float, **kwargs) -> None:
        if active[0] and event == dispatch.BACKEND_COMPILE_EVENT:
            counter[0] += 1

    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        yield counter
    finally:
        active[0] = False  # inert even if the (private) unregister below changes
        with contextlib.suppress(Exception):
            from jax._src import monitoring

            monitoring.unregister_event_duration_listener(listener)


def median_time(fn: Callable[[], Any], reps: int = 5, warmup: int = 1) -> tuple[float, list[float]]:
    """(median, all) wall seconds of ``fn()`` (its result blocked on) over ``reps`` calls."""
    for _ in range(warmup):
        jax.block_until_ready(fn())
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return statistics.median(times), times


def matmul_gflops(n: int = 2048, reps: int = 5) -> float:
    """float32 n x n matmul rate of this host now (GFLOP/s, median of ``reps``)."""
    a = jnp.ones((n, n), jnp.float32)
    f = jax.jit(lambda x: x @ x)
    med, _ = median_time(lambda: f(a), reps=reps)
    return 2 * n**3 / med / 1e9

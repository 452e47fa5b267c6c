"""Timing helpers shared by the benchmarks and the sweep: a compile counter, a median timer, the
machine's matmul rate (so timings can be read against how fast the host was at the time) and
what share of the machine a timed stretch had (``MachineShare``)."""

from __future__ import annotations

import contextlib
import os
import statistics
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
from jax._src import dispatch


class MachineShare:
    """What share of the machine a stretch of work had, for the timing stored beside it.

    Made at the beginning, ``summary()`` at the end: wall seconds, this process's CPU
    seconds (every thread: XLA's included) and their ratio, the core count and the 1-min load
    average at both ends. A stretch that had the machine alone runs near its own CPU-per-wall
    (about the core count for a training step here); one shared with other processes, or paused
    (a SIGSTOP stops the CPU clock, not the wall clock), shows a lower ratio or a load above the
    cores, so its time is not comparable."""

    def __init__(self):
        self._wall, self._cpu, self._load = time.perf_counter(), time.process_time(), _load1()

    def summary(self) -> dict[str, Any]:
        wall = time.perf_counter() - self._wall
        cpu = time.process_time() - self._cpu
        return {
            "wall_s": wall,
            "process_cpu_s": cpu,
            "cpu_per_wall": cpu / wall if wall > 0 else float("nan"),
            "cores": os.cpu_count(),
            "load1_start": self._load,
            "load1_end": _load1(),
        }


def _load1() -> float:
    try:
        return float(os.getloadavg()[0])
    except OSError:  # not every platform has it
        return float("nan")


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

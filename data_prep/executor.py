"""Per-shard executors: run ``fn(task)`` for every shard task and yield results as they complete.

* ``LocalExecutor(workers)``: a spawn-context process pool (``workers <= 1``: in this process).
* ``RayExecutor(address, num_cpus)``: the same function as Ray tasks (extra ``[ray]``); without an
  address a local Ray instance is started. On a cluster every node must see the output folder
  (shared filesystem) and have this package installed.

The work per task is identical in both (``data_prep.shards.run_shard_task`` writes its own shard
file atomically and returns its metadata), so outputs are byte-identical whichever executor ran
them. Both stop at the first failing task (cancelling the rest) and raise its exception; shards
already written stay valid and a rerun resumes from them.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import multiprocessing
import os
import sys
from typing import Any, Callable, Iterator, Sequence

# One BLAS/OpenMP thread per worker: the workers are the parallelism, and single-threaded BLAS
# keeps the floating-point results independent of the machine's core count.
_THREAD_VARS = (
    "OMP_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "MKL_NUM_THREADS",
    "VECLIB_MAXIMUM_THREADS",
    "NUMEXPR_NUM_THREADS",
)


class ExecutorError(RuntimeError):
    """The executor itself failed (a worker died, Ray is missing, ...)."""


@contextlib.contextmanager
def _single_threaded_children():
    """Sets the thread variables (unless the user set them) while worker processes start."""
    saved = {k: os.environ.get(k) for k in _THREAD_VARS}
    for k in _THREAD_VARS:
        os.environ.setdefault(k, "1")
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


class LocalExecutor:
    """Process pool on this machine.

    Args:
      workers: number of worker processes; ``<= 1`` runs the tasks in this process, in order.
    """

    def __init__(self, workers: int | None = None):
        self.workers = int(workers if workers is not None else (os.cpu_count() or 1))

    def map_unordered(self, fn: Callable[[Any], Any], tasks: Sequence[Any]) -> Iterator[Any]:
        if not tasks:
            return
        if self.workers <= 1:
            for task in tasks:
                yield fn(task)
            return
        ctx = multiprocessing.get_context("spawn")  # fork is unsafe once JAX/threads exist
        with _single_threaded_children():  # workers start on submit and copy the environment
            pool = cf.ProcessPoolExecutor(max_workers=min(self.workers, len(tasks)), mp_context=ctx)
            futures = [pool.submit(fn, t) for t in tasks]
        try:
            for fut in cf.as_completed(futures):
                try:
                    yield fut.result()
                except cf.process.BrokenProcessPool as e:
                    raise ExecutorError(
                        f"a worker process died ({e}); out of memory? Completed "
                        f"shards are kept: rerun to resume"
                    ) from e
        except BaseException:
            _terminate(pool)
            raise
        finally:
            pool.shutdown(wait=True, cancel_futures=True)


def _terminate(pool: cf.ProcessPoolExecutor) -> None:
    """Stops a pool now: pending tasks are cancelled and running workers killed (their partial
    output is only ever a temporary file, removed by the next run)."""
    pool.shutdown(wait=False, cancel_futures=True)
    if hasattr(pool, "terminate_workers"):  # Python >= 3.14
        pool.terminate_workers()
        return
    # Before 3.14 the pool exposes its processes only privately.
    for proc in list((getattr(pool, "_processes", None) or {}).values()):
        if proc.is_alive():
            proc.terminate()


class RayExecutor:
    """Ray tasks (one CPU each), local or on a cluster.

    Args:
      address: Ray cluster address (``ray.init(address=...)``); None starts a local instance.
      num_cpus: CPUs of the local instance (ignored with ``address``).
    """

    def __init__(self, address: str | None = None, num_cpus: int | None = None):
        try:
            import ray  # noqa: F401
        except ImportError as e:
            raise ExecutorError(
                "--executor ray needs Ray: pip install 'epd-jax[ray]' (or pip install ray)"
            ) from e
        self.address = address
        self.num_cpus = num_cpus

    def map_unordered(self, fn: Callable[[Any], Any], tasks: Sequence[Any]) -> Iterator[Any]:
        import ray

        if not tasks:
            return
        started = False
        if not ray.is_initialized():
            kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": True}
            if self.address:
                kwargs["address"] = self.address
            else:
                kwargs["num_cpus"] = self.num_cpus
                # Local workers import this package (and test helpers) from the driver's path.
                path = os.pathsep.join(p for p in sys.path if p)
                kwargs["runtime_env"] = {
                    "env_vars": {"PYTHONPATH": path, **{k: "1" for k in _THREAD_VARS}}
                }
            with _single_threaded_children():
                ray.init(**kwargs)
            started = True
        # Retrying a task whose worker died is safe: a shard task is idempotent.
        remote = ray.remote(num_cpus=1, max_retries=2)(fn)
        pending = [remote.remote(t) for t in tasks]
        try:
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                try:
                    result = ray.get(done[0])
                except ray.exceptions.RayTaskError:
                    raise  # the task's own exception (also an instance of the original type)
                except ray.exceptions.RayError as e:
                    raise ExecutorError(
                        f"a Ray task failed outside the prep code ({e}); "
                        f"completed shards are kept: rerun to resume"
                    ) from e
                yield result
        except BaseException:
            for ref in pending:
                ray.cancel(ref, force=True)
            raise
        finally:
            if started:
                ray.shutdown()


def make_executor(kind: str = "local", workers: int | None = None, address: str | None = None):
    """``"local"`` -> ``LocalExecutor(workers)``; ``"ray"`` -> ``RayExecutor(address, workers)``."""
    if kind == "local":
        if address:
            raise ValueError("--address is only for --executor ray")
        return LocalExecutor(workers)
    if kind == "ray":
        return RayExecutor(address, workers)
    raise ValueError(f"unknown executor {kind!r}; expected 'local' or 'ray'")

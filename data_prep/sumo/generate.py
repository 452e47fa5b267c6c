"""Scene generation jobs: one SUMO simulation per job seed -> several A2 scenario folders.

Job j of a run with seed S uses the seed sequence (S, j) for everything (network generation of
``random``, demand, SUMO's own ``--seed``, AV / focal choice, perception gaps and noise), so a run
is deterministic per seed whatever the number of workers: scenes are collected in (job, window)
order and the first N are kept. A finished job leaves a marker (``.jobs/jNNNNN.json``: its result,
seed, settings and SUMO versions) after its scenario folders, so an interrupted run rerun into the
same folder with the same seed, settings and SUMO keeps the finished jobs instead of simulating
them again (the result is the same as an uninterrupted run's).
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import shutil
import tempfile
import time

import numpy as np

from data_prep import shards
from data_prep.sumo import map_export, network, scenes, simulate


@dataclasses.dataclass(frozen=True)
class JobSettings:
    network: str = "grid"
    warmup_s: float = 60.0
    windows_per_run: int = 4
    demand: simulate.DemandSettings = simulate.DemandSettings()
    scene: scenes.SceneSettings = scenes.SceneSettings()


def _job_seed(seed: int, job: int) -> int:
    return int(np.random.SeedSequence([int(seed), int(job)]).generate_state(1)[0])


def run_job(seed: int, job: int, out_dir: str, settings: JobSettings) -> dict:
    """Simulates one run and writes its scenario folders into ``out_dir``.

    Returns:
      {"job", "scenarios": [scenario ids in window order], "seconds": wall time,
       "cpu_seconds": this process's + SUMO's CPU time}.
    """
    import os

    import sumolib

    t0, c0 = time.time(), os.times()
    js = _job_seed(seed, job)
    rng = np.random.default_rng(js)
    out = pathlib.Path(out_dir)
    ids = []
    with tempfile.TemporaryDirectory(prefix=f"sumo_job{job}_") as tmp:
        work = pathlib.Path(tmp)
        net_file, name = network.build_network(settings.network, work, js % (2**31))
        net = sumolib.net.readNet(str(net_file), withInternal=True)
        net_map = map_export.build_net_map(net)
        n_win = settings.windows_per_run
        duration = settings.warmup_s + n_win * scenes.NUM_STEPS * simulate.STEP + 1.0
        routes = work / "demand.rou.xml"
        simulate.write_demand(net, routes, rng, duration, settings.demand)
        try:
            veh, per = simulate.run_sumo(net_file, routes, work, duration, js % (2**31))
        except network.SumoError as e:
            # SUMO 1.28 occasionally segfaults (sublane model on some OSM networks). The crash is
            # deterministic for the job's inputs, so skipping the job keeps runs seed-determined;
            # ``generate`` reports every skipped job.
            if "exit -" not in str(e):
                raise
            return {
                "job": job,
                "scenarios": [],
                "seconds": time.time() - t0,
                "cpu_seconds": 0.0,
                "error": str(e).splitlines()[0],
            }
        total_steps = int(round(duration / simulate.STEP)) + 1
        fcd = simulate.read_fcd(veh, per, total_steps)
        warm = int(round(settings.warmup_s / simulate.STEP))
        for k in range(n_win):
            start = warm + k * scenes.NUM_STEPS
            scene = scenes.build_scene(fcd, start, np.random.default_rng([js, k]), settings.scene)
            if scene is None:
                continue
            sid = f"sumo-{name}-s{seed}-j{job:05d}-w{k}"
            folder = out / sid
            folder.mkdir(parents=True, exist_ok=True)
            m = settings.scene.map_margin
            path = scene["av_path"]
            bounds = (
                path[:, 0].min() - m,
                path[:, 1].min() - m,
                path[:, 0].max() + m,
                path[:, 1].max() + m,
            )
            scenes.write_scenario_parquet(
                folder / f"scenario_{sid}.parquet",
                scene,
                sid,
                name,
                start_time_s=start * simulate.STEP,
                map_id=js % (2**63),
                slice_id=f"{name}-s{seed}-j{job}",
            )
            (folder / f"log_map_archive_{sid}.json").write_text(
                json.dumps(map_export.crop(net_map, bounds))
            )
            ids.append(sid)
    c1 = os.times()
    cpu = (
        (c1.user - c0.user)
        + (c1.system - c0.system)
        + (c1.children_user - c0.children_user)
        + (c1.children_system - c0.children_system)
    )
    return {"job": job, "scenarios": ids, "seconds": time.time() - t0, "cpu_seconds": cpu}


GENERATION_FILE = "sumo_generation.json"  # versions, seed, settings and ids of a generated set
JOBS_DIR = ".jobs"  # one marker per finished job: a rerun into the same folder resumes


def _run_key(seed: int, settings: JobSettings) -> dict:
    """What a job's scenes depend on (JSON round-tripped, so it compares with a loaded marker)."""
    key = {"seed": int(seed), "settings": dataclasses.asdict(settings), "versions": sumo_versions()}
    return json.loads(json.dumps(key))


def _marker(out: pathlib.Path, job: int) -> pathlib.Path:
    return out / JOBS_DIR / f"j{job:05d}.json"


def _mark_finished(out: pathlib.Path, result: dict, key: dict) -> None:
    """Records a finished job (after its scenario folders are written) for a resumed run."""
    (out / JOBS_DIR).mkdir(exist_ok=True)
    shards.atomic_write_json(_marker(out, result["job"]), {"key": key, "result": result})


def _finished_job(out: pathlib.Path, job: int, key: dict) -> dict | None:
    """The result of job ``job`` from an earlier run into ``out`` with the same seed, settings
    and SUMO versions whose scenario folders are all still there; else None (run it)."""
    path = _marker(out, job)
    if not path.is_file():
        return None
    try:
        saved = json.loads(path.read_text())
    except json.JSONDecodeError:
        return None
    if saved.get("key") != key:
        return None
    result = saved.get("result") or {}
    if result.get("job") != job or not all(
        (out / sid).is_dir() for sid in result.get("scenarios", [])
    ):
        return None
    return result


def sumo_versions() -> dict[str, str | None]:
    """Installed versions of the packages the simulation depends on (None: not installed)."""
    from importlib import metadata

    out: dict[str, str | None] = {}
    for name in ("eclipse-sumo", "sumolib"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def generate(
    out_dir,
    num_scenes: int,
    seed: int = 0,
    workers: int = 1,
    settings: JobSettings = JobSettings(),
    progress: bool = True,
) -> dict:
    """Generates ``num_scenes`` A2 scenario folders under ``out_dir``.

    Returns:
      {"scenarios": ids in order, "jobs": job results, "seconds": wall time,
       "cpu_seconds": summed job CPU time, "scenes_per_cpu_minute": float}.
    """
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    results: dict[int, dict] = {}
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=num_scenes, unit="scene", desc=f"sumo {settings.network}")

    def have() -> int:
        n, j = 0, 0
        while j in results:  # count only the contiguous prefix: keeps the result seed-determined
            n += len(results[j]["scenarios"])
            j += 1
        return n

    key = _run_key(seed, settings)
    next_job = 0
    max_jobs = 20 * max(1, num_scenes)  # a network where no window ever qualifies must stop

    def take_finished() -> None:
        """Adopts the consecutive jobs from ``next_job`` on that an earlier run finished."""
        nonlocal next_job
        while have() < num_scenes and next_job < max_jobs:
            done = _finished_job(out, next_job, key)
            if done is None:
                return
            results[next_job] = done
            next_job += 1

    def record(result: dict) -> None:
        results[result["job"]] = result
        _mark_finished(out, result, key)

    if workers <= 1:
        while have() < num_scenes and next_job < max_jobs:
            take_finished()
            if have() >= num_scenes or next_job >= max_jobs:
                break
            record(run_job(seed, next_job, str(out), settings))
            next_job += 1
            if bar is not None:
                bar.n = min(have(), num_scenes)
                bar.refresh()
    else:
        import concurrent.futures as cf
        import multiprocessing as mp

        with cf.ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as ex:
            pending = {}
            while (have() < num_scenes or pending) and next_job <= max_jobs:
                while (
                    len(pending) < workers
                    and next_job < max_jobs
                    and have() + sum(settings.windows_per_run for _ in pending) < num_scenes
                ):
                    done_job = _finished_job(out, next_job, key)
                    if done_job is not None:
                        results[next_job] = done_job
                    else:
                        pending[ex.submit(run_job, seed, next_job, str(out), settings)] = next_job
                    next_job += 1
                if not pending:
                    if have() >= num_scenes or next_job >= max_jobs:
                        break
                    continue
                done, _ = cf.wait(pending, return_when=cf.FIRST_COMPLETED)
                for f in done:
                    pending.pop(f)
                    record(f.result())
                if bar is not None:
                    bar.n = min(have(), num_scenes)
                    bar.refresh()
    if bar is not None:
        bar.close()
    ordered = [sid for j in sorted(results) for sid in results[j]["scenarios"]]
    keep, extra = ordered[:num_scenes], ordered[num_scenes:]
    for sid in extra:
        shutil.rmtree(out / sid, ignore_errors=True)
    if len(keep) < num_scenes:
        raise network.SumoError(
            f"only {len(keep)} of {num_scenes} scenes after {next_job} runs "
            f"on {settings.network!r}: no window had an AV and a focal track"
        )
    crashed = [r for r in results.values() if "error" in r]
    for r in crashed:
        print(f"sumo: job {r['job']} skipped: {r['error']}")
    cpu = sum(r["cpu_seconds"] for r in results.values())
    # What the scenes depend on, beside them: SUMO's output changes between its releases (the
    # same seed gave other windows with another eclipse-sumo), so a data set names its versions.
    shards.atomic_write_json(
        out / GENERATION_FILE,
        {
            "versions": sumo_versions(),
            "seed": int(seed),
            "num_scenes": int(num_scenes),
            "settings": dataclasses.asdict(settings),
            "scenarios": keep,
        },
    )
    return {
        "scenarios": keep,
        "jobs": [results[j] for j in sorted(results)],
        "skipped_jobs": [r["job"] for r in crashed],
        "seconds": time.time() - t0,
        "cpu_seconds": cpu,
        "scenes_per_cpu_minute": len(keep) / max(cpu / 60.0, 1e-9),
    }

"""The training loop over two processes (``jax.distributed`` on localhost, CPU collectives through
gloo, one CPU device per process): the same parameters as one process with the same global batch,
and a checkpoint written by both processes and resumed by both.

Two worker subprocesses each call ``jax.distributed.initialize`` and then
``loop.train_and_evaluate`` into one shared workdir: 2 updates (checkpoint at step 2), then a
``resume=True`` call to 4 updates (the collective Orbax restore, then the save at step 4 and the
export). The reference is one process (this one, one device) training the same config for 4
updates straight. Each process reads only its half of every global batch of 4 scenes
(``train.process_part``) and the loop assembles the global batch with
``jax.make_array_from_process_local_data``.

Tolerance: the two runs differ only in how the batch sums are reduced (one device vs a gloo
all-reduce over two), so the parameters agree to float32 rounding: rtol 1e-5, atol 1e-6, as the
4-simulated-device test (tests/test_sharding.py); training moves the parameters by ~1e-3 (lr 1e-3,
Adam), three orders of magnitude above that, so a wrong batch, key or restore would fail it.
"""

from __future__ import annotations

import json
import os
import pathlib
import re
import socket
import subprocess
import sys
import textwrap
import time

import jax
import numpy as np
import pytest
from _scenes import parity_record
from conftest import REPO
from flax import nnx

from epd_jax import checkpoint, data, loop, train
from epd_jax import model as model_lib
from epd_jax.config import Config, replace
from epd_jax.schema import SceneSizes, empty_record

SIZES = SceneSizes(max_agents=7, max_map_elements=20)  # the parity scene S2's size
NUM_SCENES = 8  # two epochs of two global batches of 4 in 4 updates
TINY = {
    "model.hidden": 8,
    "model.num_heads": 2,
    "model.num_freq_bands": 4,
    "model.num_encoder_layers": 0,
    "model.num_denoiser_layers": 1,
    "train.batch_size": 4,
    "train.max_steps": 4,
    "train.log_every": 1,
    "train.checkpoint_every": 2,
    "train.lr": 1e-3,
    "train.warmup_epochs": 0,
    "train.seed": 3,
}
RTOL, ATOL = 1e-5, 1e-6
TIMEOUT_S = 600  # whole test; it takes ~4 min on 2 busy cores (compiles dominate)

WORKER = textwrap.dedent("""
    import json, sys
    shards, work, out, cfg_json, port, pid = sys.argv[1:7]
    import jax
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(
        coordinator_address=f"localhost:{port}", num_processes=2, process_id=int(pid)
    )
    import numpy as np
    from epd_jax import loop
    from epd_jax.config import Config, replace
    assert jax.process_count() == 2 and len(jax.devices()) == 2, jax.devices()
    assert len(jax.local_devices()) == 1, jax.local_devices()
    cfg = Config.from_dict(json.loads(cfg_json))
    first = loop.train_and_evaluate(
        replace(cfg, **{"train.max_steps": 2}), shards, None, work, progress=False, export=False
    )
    second = loop.train_and_evaluate(cfg, shards, None, work, resume=True, progress=False)
    params = [np.asarray(jax.device_get(x)) for x in jax.tree.leaves(second.state.params)]
    np.savez(
        out,
        *params,
        losses=np.array(first.losses + second.losses),
        runs=np.array([[first.steps, first.steps_run], [second.steps, second.steps_run]]),
    )
    print("export", second.export)
    jax.distributed.shutdown()
    print("OK")
""")


def scene_prepare(folder, priors, sizes):
    """Shard-writer ``prepare``: scene ``k`` is a parity scene (S2 or S1 cut to S2's size), its
    history and future stretched by a per-scene factor (eight different scenes)."""
    k = int(pathlib.Path(folder).name[1:])
    rec = empty_record(sizes)
    rec.update(parity_record("S2" if k % 2 else "S1", sizes.max_agents, sizes.max_map_elements))
    f = np.float32(1.0 + 0.01 * k)
    for name in ("agent_x", "agent_y", "agent_cps_hist", "agent_cps_fut"):
        rec[name] = rec[name] * f
    rec["scenario_id"] = f"m{k}"
    rec["agent_ids"] = [f"a{i}" for i in range(sizes.max_agents)]
    rec["num_agents_total"] = np.asarray(sizes.max_agents, np.int32)
    rec["num_map_elements_total"] = np.asarray(sizes.max_map_elements, np.int32)
    return rec, {"scenario_id": rec["scenario_id"], "timings": {}}


@pytest.fixture(scope="module")
def shard_dir(tmp_path_factory):
    from data_prep import shards
    from data_prep.executor import LocalExecutor

    root = tmp_path_factory.mktemp("mp")
    folders = []
    for k in range(NUM_SCENES):
        (root / "raw" / f"m{k}").mkdir(parents=True)
        folders.append(str(root / "raw" / f"m{k}"))
    shards.build_dataset(
        folders,
        root / "shards",
        sizes=SIZES,
        dataset="synthetic",
        split="train",
        priors=None,
        priors_identity={"sha256": "p"},
        prepare="test_multiprocess:scene_prepare",
        executor=LocalExecutor(1),
        shard_size=3,  # shards of 3, 3, 2: batches span shards
    )
    return root / "shards"


def test_process_parts_of_a_batch_stream_make_the_whole_batch(shard_dir):
    """What each process reads (``part``) is its rows of the one-process batch, padding included,
    with the one-process cursor; single-process meshes have no part."""
    ds = data.ShardDataset(shard_dir)
    kw = dict(seed=1, drop_last=False, num_epochs=2)  # 8 scenes in batches of 3: 3, 3, 2 + pad
    whole = list(ds.batches(3, **kw))
    parts = [np.array([0]), np.array([1, 2])]
    split = [list(ds.batches(3, part=p, **kw)) for p in parts]
    assert len(whole) == 6 and all(len(s) == 6 for s in split)
    assert not whole[2].arrays["scene_valid"][2]
    for w, *ps in zip(whole, *split):
        assert [sid for p in ps for sid in p.scenario_ids] == w.scenario_ids
        assert all(p.cursor == w.cursor for p in ps)
        for name, arr in w.arrays.items():
            np.testing.assert_array_equal(np.concatenate([p.arrays[name] for p in ps]), arr)
    with pytest.raises(ValueError, match="ascending distinct"):
        next(ds.batches(3, part=np.array([2, 1])))
    assert train.process_part(train.make_mesh(), 4) is None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _start_workers(shard_dir, work, out_dir, cfg) -> list[subprocess.Popen]:
    """Starts the two workers (process ids 0 and 1 of one ``jax.distributed`` job); their stdout
    and stderr go to ``out_dir/worker<i>.out|.err`` (files: a full pipe would block a worker)."""
    port = _free_port()
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    # One CPU device per process, whatever the caller's flags say (conftest's flags stay).
    flags = re.sub(r"--xla_force_host_platform_device_count=\S+", "", env.get("XLA_FLAGS", ""))
    env["XLA_FLAGS"] = flags.strip()
    env.pop("JAX_NUM_CPU_DEVICES", None)
    cfg_json = json.dumps(cfg.to_dict())
    procs = []
    for i in range(2):
        with (
            open(out_dir / f"worker{i}.out", "w") as out,
            open(out_dir / f"worker{i}.err", "w") as err,
        ):
            procs.append(
                subprocess.Popen(
                    [sys.executable, "-c", WORKER, str(shard_dir), str(work)]
                    + [str(out_dir / f"p{i}.npz"), cfg_json, str(port), str(i)],
                    cwd=REPO,
                    env=env,
                    stdout=out,
                    stderr=err,
                )
            )
    return procs


def _stop(procs) -> None:
    for p in procs:
        if p.poll() is None:
            p.kill()
        p.wait()


def _wait_workers(procs, out_dir, deadline: float) -> list[str]:
    """Waits for both workers until ``deadline`` (then kills them); fails with both workers'
    stdout and stderr unless both exited 0. Returns their stdouts."""
    timed_out = False
    for p in procs:
        try:
            p.wait(timeout=max(deadline - time.monotonic(), 1))
        except subprocess.TimeoutExpired:
            timed_out = True
            break
    _stop(procs)
    read = lambda i, ext: (out_dir / f"worker{i}.{ext}").read_text()
    if timed_out or any(p.returncode != 0 for p in procs):
        report = "\n".join(
            f"--- worker {i} (rc {p.returncode}) stdout:\n{read(i, 'out')[-3000:]}\n"
            f"--- stderr:\n{read(i, 'err')[-6000:]}"
            for i, p in enumerate(procs)
        )
        pytest.fail(f"two-process training failed (timed out: {timed_out}):\n{report}")
    return [read(i, "out") for i in range(len(procs))]


def _metric_rows(workdir):
    return [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]


def test_two_process_training_equals_one_process_training(shard_dir, tmp_path):
    """Two-process training equals one-process training (parameters to float32 rounding); the
    checkpoint both processes wrote at step 2 is resumed by both (the step count continues, the
    metrics rows are not duplicated)."""
    cfg = replace(Config(), data=SIZES, **TINY)
    work = tmp_path / "two"
    deadline = time.monotonic() + TIMEOUT_S
    procs = _start_workers(shard_dir, work, tmp_path, cfg)
    try:  # the reference runs here meanwhile (the workers wait on each other at times)
        ref = loop.train_and_evaluate(cfg, shard_dir, None, tmp_path / "one", progress=False)
    except BaseException:
        _stop(procs)
        raise
    outs = _wait_workers(procs, tmp_path, deadline)
    assert all(o.strip().endswith("OK") for o in outs)
    assert ref.steps == 4
    want = [np.asarray(jax.device_get(x)) for x in jax.tree.leaves(ref.state.params)]
    _, init, _ = train.split_model(model_lib.EPDiffuser(cfg.model, nnx.Rngs(cfg.train.seed)))
    init = jax.tree.leaves(init)

    got = [np.load(tmp_path / f"p{i}.npz") for i in range(2)]
    for g in got:  # both processes: 2 updates, then a resume that ran 2 more
        np.testing.assert_array_equal(g["runs"], [[2, 2], [4, 2]])
    leaves = [[g[f"arr_{j}"] for j in range(len(want))] for g in got]
    for a, b in zip(*leaves):  # replicated: the two processes hold the same parameters
        np.testing.assert_array_equal(a, b)
    moved = max(float(np.max(np.abs(w - np.asarray(i)))) for w, i in zip(want, init))
    diff = max(float(np.max(np.abs(a - w))) for a, w in zip(leaves[0], want))
    print(f"max |two - one| = {diff:.3g}, max |one - init| = {moved:.3g}")
    assert moved > 1000 * ATOL  # training moved them: the comparison is not vacuous
    for a, w in zip(leaves[0], want):
        np.testing.assert_allclose(a, w, rtol=RTOL, atol=ATOL)
    np.testing.assert_allclose(got[0]["losses"], ref.losses, rtol=RTOL)

    # The checkpoints both processes wrote: steps 2 and 4, the cursor of the one-process run.
    with checkpoint.Checkpointer(work / "checkpoints") as ck:
        assert ck.steps() == [2, 4]
        _, cursor, _ = ck.restore(ref.state)
    with checkpoint.Checkpointer(tmp_path / "one" / "checkpoints") as ck:
        assert ck.restore(ref.state)[1] == cursor
    assert "resumed from" in outs[0] and "resumed from" not in outs[1]  # process 0 logs

    # One metrics writer: every step once, the losses of the one-process run.
    rows = _metric_rows(work)
    assert [r["step"] for r in rows] == [1, 2, 3, 4]
    np.testing.assert_allclose(
        [r["loss"] for r in rows], [r["loss"] for r in _metric_rows(tmp_path / "one")], rtol=RTOL
    )
    assert json.loads((work / "config.json").read_text())["train"]["max_steps"] == 4

    # The export both processes wrote holds the final parameters.
    exported = checkpoint.load_model(work / "export" / "step_00000004")
    for a, w in zip(jax.tree.leaves(exported.params), leaves[0]):
        np.testing.assert_array_equal(np.asarray(a), w)

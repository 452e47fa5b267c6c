"""Loader (epd_jax.data): manifest/config check, seeded shuffling, batches, cursor resume, subsets."""

from __future__ import annotations

import json
import pathlib
import shutil

import numpy as np
import pytest
from test_shards import FAKE, TINY, assert_records_equal, fake_prepare, make_raw

from data_prep import shards
from data_prep.executor import LocalExecutor
from epd_jax import config as config_mod
from epd_jax import data
from epd_jax.schema import fixed_fields

N = 11  # scenes: shards of 3, 3, 3, 2


@pytest.fixture(scope="module")
def shard_dir(tmp_path_factory) -> pathlib.Path:
    root = tmp_path_factory.mktemp("data")
    folders = make_raw(root / "raw", N + 1, bad=(7,))  # one skipped: 11 scenes remain
    shards.build_dataset(
        folders,
        root / "out",
        sizes=TINY,
        dataset="synthetic",
        split="train",
        priors=None,
        priors_identity={"sha256": "p"},
        prepare=FAKE,
        executor=LocalExecutor(1),
        shard_size=3,
    )
    return root / "out"


@pytest.fixture(scope="module")
def originals(shard_dir):
    raw = shard_dir.parent / "raw"
    return {p.name: fake_prepare(p, None, TINY)[0] for p in raw.iterdir() if p.name != "s007"}


def tiny_config(**changes):
    cfg = config_mod.replace(
        config_mod.Config(),
        data=TINY,
        **{
            "model.hist_degree": TINY.hist_degree,
            "model.fut_degree": TINY.fut_degree,
            "model.map_degree": TINY.map_degree,
            "model.hist_steps": TINY.hist_steps,
            "model.fut_steps": TINY.fut_steps,
        },
    )
    return config_mod.replace(cfg, **changes)


def test_manifest_matches_config_or_names_the_field(shard_dir, tmp_path):
    data.ShardDataset(shard_dir, tiny_config())  # matches
    with pytest.raises(
        data.ManifestMismatchError,
        match=r"manifest\.json.*sizes\.max_agents is 4 in the manifest but 64",
    ):
        data.ShardDataset(shard_dir, tiny_config(**{"data.max_agents": 64}))
    with pytest.raises(data.ManifestMismatchError, match=r"sizes\.fut_degree .* Config\.model"):
        data.ShardDataset(shard_dir, tiny_config(**{"model.fut_degree": 5}))
    copy = tmp_path / "copy"
    shutil.copytree(shard_dir, copy)
    m = json.loads((copy / "manifest.json").read_text())
    m["schema_version"] = 999
    (copy / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(data.ManifestMismatchError, match=r"copy/manifest\.json.*schema_version"):
        data.ShardDataset(copy, tiny_config())
    with pytest.raises(data.ShardFormatError, match="no manifest"):
        data.ShardDataset(tmp_path)


def test_batches_have_fixed_shapes_and_the_right_rows(shard_dir, originals):
    ds = data.ShardDataset(shard_dir)
    assert ds.num_scenes == N and ds.num_shards == 4
    batches = list(ds.batches(4, seed=1, num_epochs=1, drop_last=False))
    assert len(batches) == 3  # ceil(11 / 4)
    seen = []
    for b in batches:
        for name, (dtype, shape) in fixed_fields(TINY).items():
            assert b.arrays[name].shape == (4,) + shape and b.arrays[name].dtype == dtype, name
        assert b.arrays["scene_valid"].dtype == bool
        for i, sid in enumerate(b.scenario_ids):
            if not b.arrays["scene_valid"][i]:
                assert sid == "" and not b.arrays["agent_valid"][i].any()
                assert (b.arrays["agent_type"][i] == -1).all()
                continue
            seen.append(sid)
            for name in fixed_fields(TINY):
                np.testing.assert_array_equal(b.arrays[name][i], originals[sid][name], name)
    assert sorted(seen) == sorted(originals)  # every scene exactly once per epoch
    assert [b.arrays["scene_valid"].sum() for b in batches] == [4, 4, 3]


def test_drop_last_and_epochs(shard_dir):
    ds = data.ShardDataset(shard_dir)
    batches = list(ds.batches(4, seed=1, num_epochs=3, window=2))
    assert len(batches) == 3 * (N // 4)
    for e in range(3):
        ids = [s for b in batches[2 * e : 2 * e + 2] for s in b.scenario_ids]
        assert len(set(ids)) == 8 and all(b.arrays["scene_valid"].all() for b in batches)
    assert batches[-1].cursor.epoch == 2  # remainder of 3 scenes not yet skipped


def test_shuffling_is_seeded(shard_dir):
    ds = data.ShardDataset(shard_dir)

    def ids(seed, epochs=1, window=1):
        return [
            s
            for b in ds.batches(1, seed=seed, num_epochs=epochs, window=window)
            for s in b.scenario_ids
        ]

    assert ids(5) == ids(5)
    assert ids(5) != ids(6)
    two = ids(5, epochs=2)
    assert two[:N] == ids(5) and two[:N] != two[N:] and sorted(two[N:]) == sorted(two[:N])
    # Independent reconstruction of epoch 0 with window 1: shard order then rows within shards.
    order = np.random.default_rng([5, 0]).permutation(4)
    want = []
    for w0, k in enumerate(order):
        rows = ds._rows[k]
        perm = np.random.default_rng([5, 0, 1 + w0]).permutation(len(rows))
        want += [ds._ids[k][r] for r in rows[perm]]
    assert ids(5) == want
    assert ids(5, window=4) != want  # one window over all shards mixes differently


@pytest.mark.parametrize("drop_last,window", [(True, 2), (False, 1), (False, 3)])
def test_cursor_resume_gives_identical_batches(shard_dir, drop_last, window):
    ds = data.ShardDataset(shard_dir)
    full = list(ds.batches(3, seed=7, num_epochs=3, window=window, drop_last=drop_last))
    for stop in (1, 3, len(full) // 2, len(full) - 2):
        saved = json.loads(json.dumps(full[stop].cursor.to_dict()))  # as a checkpoint stores it
        fresh = data.ShardDataset(shard_dir)
        resumed = list(
            fresh.batches(
                3,
                cursor=data.Cursor.from_dict(saved),
                num_epochs=3,
                window=window,
                drop_last=drop_last,
            )
        )
        assert len(resumed) == len(full) - stop - 1
        for a, b in zip(full[stop + 1 :], resumed):
            assert a.scenario_ids == b.scenario_ids and a.cursor == b.cursor
            for name in a.arrays:
                np.testing.assert_array_equal(a.arrays[name], b.arrays[name])
    with pytest.raises(ValueError, match="window"):
        next(ds.batches(3, cursor=full[0].cursor, window=window + 1))


def test_subset_and_records(shard_dir, originals):
    keep = ["s010", "s002", "s004"]
    ds = data.ShardDataset(shard_dir, subset=keep)
    assert ds.num_scenes == 3 and ds.scenario_ids == ["s002", "s004", "s010"]
    records = list(ds.records(chunk=2))
    assert [r["scenario_id"] for r in records] == ["s002", "s004", "s010"]
    for r in records:
        assert_records_equal(r, originals[r["scenario_id"]])
    ids = {s for b in ds.batches(2, num_epochs=1, drop_last=False) for s in b.scenario_ids}
    assert ids == set(keep) | {""}
    with pytest.raises(data.ShardFormatError, match="1 requested scenario ids are not"):
        data.ShardDataset(shard_dir, subset=keep + ["s007"])
    assert data.ShardDataset(shard_dir, subset=keep + ["s007"], missing_ok=True).num_scenes == 3
    full = list(data.ShardDataset(shard_dir).records())
    assert [r["scenario_id"] for r in full] == sorted(originals)


def test_stack_records_matches_batches(originals):
    recs = [originals["s000"], originals["s001"]]
    stacked = data.stack_records(recs, TINY)
    for name, (dtype, shape) in fixed_fields(TINY).items():
        assert stacked[name].shape == (2,) + shape and stacked[name].dtype == dtype
        np.testing.assert_array_equal(stacked[name][1], recs[1][name])


def test_shard_checksums_are_verified(shard_dir, tmp_path):
    """One flipped byte in a shard is refused by name before it is used (the manifest's sha256);
    ``verify=False`` (the commands' ``--no-verify``) reads the file as it is."""
    bad = tmp_path / "bad"
    shutil.copytree(shard_dir, bad)
    target = sorted(bad.glob("shard-*.arrow"))[1]
    blob = bytearray(target.read_bytes())
    blob[len(blob) // 2] ^= 0x01  # inside the record batch, not the footer: Arrow still reads it
    target.write_bytes(bytes(blob))
    ds = data.ShardDataset(bad)
    with pytest.raises(data.ShardFormatError, match=rf"{target.name}: sha256 .* does not match"):
        list(ds.records())
    with pytest.raises(data.ShardFormatError, match=target.name):
        for _ in ds.batches(2, seed=0, num_epochs=1):
            pass
    unchecked = data.ShardDataset(bad, verify=False)
    assert len(list(unchecked.records())) == N
    good = data.ShardDataset(shard_dir)  # the untouched copy verifies
    assert len(list(good.records())) == N

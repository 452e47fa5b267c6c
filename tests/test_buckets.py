"""Size buckets (epd_jax.buckets, ShardDataset.batches(buckets=...), train.size_buckets): the
choice of shapes, a scene's outputs unchanged by the padding it is given (encoder tokens,
predicted noise, samples with fixed noise), a bucketed stream that sees every scene once per epoch
and resumes exactly, and a training run that compiles its step once per bucket."""

from __future__ import annotations

import pathlib
import zlib

import jax
import numpy as np
import pytest
from flax import nnx
from test_model import TINY as TINY_MODEL
from test_model import _inputs, _noise, _run, random_model

from data_prep import shards
from data_prep.executor import LocalExecutor
from epd_jax import buckets, data, sampler
from epd_jax.config import Config
from epd_jax.schema import SceneSizes, empty_record, fixed_fields

SIZES = SceneSizes(max_agents=32, max_map_elements=24, hist_steps=5, fut_steps=6)
NUM = 13


# --------------------------------------------------------------------------------------------
# Choosing the shapes
# --------------------------------------------------------------------------------------------


def test_choose_hand_cases():
    caps = (256, 256)
    # The two real WOMD scenes (71 / 212 and 189 / 125 agents / map elements), the A2 scenario
    # (38 / 83) and three small SUMO-like scenes.
    na, nm = [71, 189, 38, 10, 12, 20], [212, 125, 83, 20, 30, 40]
    b = buckets.choose(na, nm, caps, max_buckets=10)
    assert b.shapes == ((16, 32), (32, 64), (64, 128), (128, 256), (256, 128))
    # Every scene's natural bucket is the smallest power of two >= its counts on each axis.
    assert [b.shapes[i] for i in b.assign(np.array(na), np.array(nm))] == [
        (128, 256),
        (256, 128),
        (64, 128),
        (16, 32),
        (16, 32),
        (32, 64),
    ]
    one = buckets.choose(na, nm, caps, max_buckets=1)
    assert one.shapes == ((256, 256),)  # one shape: it must hold the largest scene on each axis
    three = buckets.choose(na, nm, caps, max_buckets=3)
    assert len(three.shapes) == 3
    for a, m, i in zip(na, nm, three.assign(np.array(na), np.array(nm))):
        assert three.shapes[i][0] >= a and three.shapes[i][1] >= m
    with pytest.raises(ValueError, match="exceeds the caps"):
        buckets.choose([300], [10], caps)
    assert buckets.candidates(160, 16) == [16, 32, 64, 128, 160]


# --------------------------------------------------------------------------------------------
# The padding does not change a scene's outputs
# --------------------------------------------------------------------------------------------


def _padded(rec: dict, a_cap: int, m_cap: int) -> dict:
    """``rec`` with padding rows appended up to (a_cap, m_cap) (the schema's padded values)."""
    out = dict(rec)
    for k, v in rec.items():
        v = np.asarray(v)
        axis_len = a_cap if k.startswith("agent_") else m_cap if k.startswith("map_") else None
        if axis_len is None or v.ndim == 0:
            continue
        fill = -1 if k in ("agent_type", "agent_category", "map_type") else 0
        pad = np.full((axis_len - v.shape[0],) + v.shape[1:], fill, v.dtype)
        out[k] = np.concatenate([v, pad])
    return out


@pytest.fixture(scope="module")
def model():
    return random_model(TINY_MODEL)


def test_padding_rows_change_no_output(model):
    """Scene S2 (7 agents, 20 map elements) as is and padded to 16 / 32: the same tokens, noise
    predictions and samples (fixed initial noise) on its real rows."""
    from _scenes import fields_with_inputs, parity_record

    rec = parity_record("S2")
    big = _padded(rec, 16, 32)
    x_t, t = _noise(7)
    xb = np.concatenate([np.asarray(x_t), np.full((3, 9, 12), 5.0, np.float32)], axis=1)
    tb = np.concatenate([np.asarray(t), np.full((3, 9), 500, np.int32)], axis=1)
    enc, eps, _ = _run(model, _inputs(rec), x_t, t)
    enc_b, eps_b, _ = _run(model, _inputs(big), xb, tb)
    np.testing.assert_allclose(np.asarray(eps_b)[:, :7], np.asarray(eps), atol=2e-5, rtol=0)
    np.testing.assert_allclose(np.asarray(enc_b.map_tokens)[:20], enc.map_tokens, atol=2e-5)
    np.testing.assert_allclose(np.asarray(enc_b.agent_cond)[:7], enc.agent_cond, atol=2e-5)
    real = np.asarray(enc.pl2a_mask)
    np.testing.assert_array_equal(np.asarray(enc_b.pl2a_mask)[:7, :20], real)
    np.testing.assert_allclose(  # edge embeddings between real elements
        np.asarray(enc_b.r_pl2a)[:7, :20][real], np.asarray(enc.r_pl2a)[real], atol=2e-5
    )
    assert not np.asarray(enc_b.pl2a_mask)[:, 20:].any()  # padding is never attended to
    assert not np.asarray(enc_b.a2a_mask)[:, 7:].any()

    graphdef, params, rest = nnx.split(model, nnx.Param, ...)
    cfg = Config(model=TINY_MODEL)
    sample = sampler.make_sample_fn(graphdef, cfg, num_samples=3, ddim_steps=2)
    x_T = np.asarray(x_t)[None]
    x_Tb = xb[None]
    out = sample((params, rest), fields_with_inputs([rec]), jax.random.key(0), x_T)
    out_b = sample((params, rest), fields_with_inputs([big]), jax.random.key(0), x_Tb)
    np.testing.assert_allclose(
        np.asarray(out_b["x0"])[:, :, :7], np.asarray(out["x0"]), atol=1e-4, rtol=0
    )


# --------------------------------------------------------------------------------------------
# The bucketed stream
# --------------------------------------------------------------------------------------------


def counts_of(name: str) -> tuple[int, int]:
    h = zlib.crc32(name.encode())
    return 1 + h % SIZES.max_agents, 1 + (h // 97) % SIZES.max_map_elements


def prefix_prepare(folder, priors, sizes, split="train"):
    """A random record whose real agents / map elements are a prefix of the rows (as data prep
    writes them), their counts a function of the folder name."""
    name = pathlib.Path(folder).name
    rng = np.random.default_rng(zlib.crc32(name.encode()))
    n_a, n_m = counts_of(name)
    rec = empty_record(sizes)
    for field, (dtype, shape) in fixed_fields(sizes).items():
        if dtype.kind == "f":
            rec[field] = rng.normal(size=shape).astype(dtype)
    rec["agent_valid"][:n_a] = True
    rec["map_valid"][:n_m] = True
    rec["agent_type"][:n_a] = 0
    rec["map_type"][:n_m] = 0
    rec["scenario_id"] = name
    rec["agent_ids"] = [f"a{i}" if i < n_a else "" for i in range(sizes.max_agents)]
    return rec, {"scenario_id": name, "timings": {}}


@pytest.fixture(scope="module")
def shard_dir(tmp_path_factory) -> pathlib.Path:
    root = tmp_path_factory.mktemp("buckets")
    folders = []
    for i in range(NUM):
        f = root / "raw" / f"b{i:03d}"
        f.mkdir(parents=True)
        folders.append(str(f))
    shards.build_dataset(
        folders,
        root / "out",
        sizes=SIZES,
        dataset="synthetic",
        split="train",
        priors=None,
        priors_identity={"sha256": "p"},
        prepare="test_buckets:prefix_prepare",
        executor=LocalExecutor(1),
        shard_size=4,
    )
    return root / "out"


def test_scene_counts_are_the_prefixes(shard_dir):
    ds = data.ShardDataset(shard_dir)
    na, nm = ds.scene_counts()
    want = [counts_of(sid) for sid in ds.scenario_ids]
    assert list(zip(na.tolist(), nm.tolist())) == want


def test_bucketed_epoch_sees_every_scene_once_in_its_shape_and_resumes_exactly(shard_dir):
    ds = data.ShardDataset(shard_dir)
    b = ds.buckets(max_buckets=3, min_size=8)
    assert 1 < len(b.shapes) <= 3
    na, nm = ds.scene_counts()
    count = dict(zip(ds.scenario_ids, zip(na.tolist(), nm.tolist())))
    seen = []
    stream = ds.batches(3, seed=5, buckets=b, drop_last=False, num_epochs=1)
    for batch in stream:
        a_b = batch.arrays["agent_valid"].shape[1]
        m_b = batch.arrays["map_valid"].shape[1]
        assert (a_b, m_b) in b.shapes
        assert batch.arrays["map_cps"].shape[1] == m_b and batch.arrays["agent_x"].shape[1] == a_b
        for sid, ok in zip(batch.scenario_ids, batch.arrays["scene_valid"]):
            if ok:
                assert count[sid][0] <= a_b and count[sid][1] <= m_b
                # the smallest bucket that holds it
                assert b.shapes[b.of(*count[sid])] == (a_b, m_b)
                seen.append(sid)
    assert sorted(seen) == sorted(ds.scenario_ids)

    # Resume after batch 2 of epoch 1 gives exactly the batches that follow.
    def take(it, n):
        return [next(it) for _ in range(n)]

    full = take(ds.batches(3, seed=5, buckets=b), 9)
    head = take(ds.batches(3, seed=5, buckets=b), 4)
    cursor = data.Cursor.from_dict(head[-1].cursor.to_dict())  # as saved with a checkpoint
    tail = take(ds.batches(3, seed=5, buckets=b, cursor=cursor), 5)
    for x, y in zip(full[4:], tail):
        assert x.scenario_ids == y.scenario_ids
        for k in x.arrays:
            np.testing.assert_array_equal(x.arrays[k], y.arrays[k])
    # A cursor of an unbucketed stream (or other buckets) is refused.
    plain = next(ds.batches(3, seed=5)).cursor
    with pytest.raises(ValueError, match="buckets="):
        next(ds.batches(3, seed=5, buckets=b, cursor=plain))


# --------------------------------------------------------------------------------------------
# Training compiles once per bucket
# --------------------------------------------------------------------------------------------


def _shrunk(rec: dict, n_a: int, n_m: int, sizes: SceneSizes) -> dict:
    """The real scene with only its first n_a agents / n_m map elements (the rest padding)."""
    out = dict(rec)
    pad = empty_record(sizes)
    for name, axis in buckets._axes():
        v = np.array(rec[name])
        v[n_a if axis == "agents" else n_m :] = pad[name][n_a if axis == "agents" else n_m :]
        out[name] = v
    out["agent_ids"] = list(rec["agent_ids"][:n_a]) + [""] * (sizes.max_agents - n_a)
    return out


@pytest.fixture(scope="module")
def mixed_real_shards(tmp_path_factory):
    from conftest import shared_path
    from test_eval import A2_ID, _permuted, write_variants

    from data_prep.priors import load_priors
    from data_prep.scene import prepare_scenario

    sizes = SceneSizes()
    folder = shared_path("data", "real", "argoverse2", "motion_forecasting", A2_ID)
    rec, _ = prepare_scenario(
        folder, load_priors(shared_path("data", "priors"), "argoverse2"), sizes
    )
    n_a, n_m = int(rec["agent_valid"].sum()), int(rec["map_valid"].sum())
    # Focal agent and AV first, so that the shrunk copies keep them.
    first = [int(rec["focal_index"]), int(rec["av_index"])]
    rest = [i for i in range(sizes.max_agents) if i not in first]
    rec = _permuted(rec, np.array(first + rest))
    variants = {
        "full": dict(rec, scenario_id="full"),
        "small": dict(_shrunk(rec, 10, 30, sizes), scenario_id="small"),
        "tiny": dict(_shrunk(rec, 8, 20, sizes), scenario_id="tiny"),
    }
    assert n_a > 10 and n_m > 30
    return write_variants(variants, tmp_path_factory.mktemp("mixed"), sizes, "train")


def test_training_compiles_its_step_once_per_bucket(
    mixed_real_shards, big_val_shards, tmp_path, monkeypatch
):
    """Training in buckets: one executable per bucket. Its validation monitor, on shards at
    larger caps than Config.data, runs in buckets too and gives the numbers of the same scenes at
    the training caps in the same buckets; a size other than the caps is still refused."""
    from epd_jax import loop, train
    from epd_jax.config import replace

    made, made_eval = [], []
    real, real_eval = train.make_train_step, train.make_eval_step

    def recording(*a, **k):
        made.append(real(*a, **k))
        return made[-1]

    def recording_eval(*a, **k):
        made_eval.append(real_eval(*a, **k))
        return made_eval[-1]

    monkeypatch.setattr(train, "make_train_step", recording)
    monkeypatch.setattr(train, "make_eval_step", recording_eval)
    cfg = replace(
        Config(),
        **{
            "model.hidden": 16,
            "model.num_heads": 2,
            "model.num_freq_bands": 4,
            "model.num_encoder_layers": 0,
            "model.num_denoiser_layers": 1,
            "train.batch_size": 1,
            "train.max_steps": 6,
            "train.size_buckets": 2,
            "train.log_every": 1,
            "train.eval_every": 6,
        },
    )
    logs = []
    res = loop.train_and_evaluate(
        cfg, mixed_real_shards, big_val_shards, tmp_path / "w", progress=False, log=logs.append
    )
    small = data.ShardDataset(mixed_real_shards)
    shapes = small.buckets(2).shapes
    assert len(shapes) == 2 and any(str(list(shapes)) in m for m in logs)
    assert res.steps == 6 and np.all(np.isfinite(res.losses))
    assert made[0]._cache_size() == 2  # one executable per bucket, not per batch

    big = data.ShardDataset(big_val_shards)
    assert big.buckets(2).shapes == shapes == ((16, 32), (64, 128))
    assert any(f"3 scenes at caps (128, 256), size buckets {list(shapes)}" in m for m in logs)
    assert made_eval[0]._cache_size() == 2  # the validation monitor: one per bucket
    mesh = train.make_mesh()
    ref = loop.validate(
        made_eval[0],  # compiled for these shapes: the same executables, other inputs
        res.state,
        small,
        cfg,
        mesh,
        jax.device_put(jax.random.key(cfg.train.seed), train.replicated(mesh)),  # the loop's
        buckets=small.buckets(2),
    )
    assert set(res.last_val) == {"val_loss", "val_minADE_1", "val_minFDE_1"}
    for k, v in ref.items():
        assert np.isfinite(v) and res.last_val[k] == pytest.approx(v, rel=1e-5), k
    assert made_eval[0]._cache_size() == 2
    # Only the caps may differ.
    assert loop.open_val(big, cfg) is big
    bad = dict(big.manifest, sizes=dict(big.manifest["sizes"], hist_steps=40))
    with pytest.raises(data.ManifestMismatchError, match="sizes.hist_steps is 40"):
        data.check_manifest(bad, cfg, "val/manifest.json", any_caps=True)
    with pytest.raises(data.ManifestMismatchError, match="sizes.max_agents is 128"):
        data.check_manifest(big.manifest, cfg, "val/manifest.json")


def test_bucketed_sampling_gives_each_scene_the_samples_of_the_padded_batch(
    mixed_real_shards, tmp_path
):
    """The evaluation driver's sampler with buckets on and off: the same futures per scene (the
    noise is drawn per agent), with the small scenes sampled at their bucket's shape."""
    from epd_jax import checkpoint
    from epd_jax import evaluate as ev_lib
    from epd_jax.config import EvalConfig

    cfg = Config(model=TINY_MODEL)
    model = random_model(TINY_MODEL, seed=3)
    checkpoint.export_model(tmp_path / "m", nnx.state(model, nnx.Param), cfg)
    loaded = checkpoint.load_model(tmp_path / "m")
    ds = data.ShardDataset(mixed_real_shards)
    recs = list(ds.records())
    b = ev_lib.buckets_for(ds, EvalConfig(size_buckets=3))
    # 10 / 30 and 8 / 20 agents / map elements share (16, 32); the full scene (38 / 83) (64, 128).
    assert b.shapes == ((16, 32), (64, 128)) and ds.sizes.max_agents == 64
    on = ev_lib.ModelSampler(loaded, 4, 2, 1, seed=1, postprocess=False, buckets=b)
    off = ev_lib.ModelSampler(loaded, 4, 2, 1, seed=1, postprocess=False, buckets=None)
    shapes = set()
    for i, rec in enumerate(recs):
        shapes.add(on._shape(on.host_batch([rec])))
        raw_on, fut_on = on([rec], i)
        raw_off, fut_off = off([rec], i)
        n = int(rec["agent_valid"].sum())
        np.testing.assert_allclose(
            raw_on["traj_scene"][:, :, :n], raw_off["traj_scene"][:, :, :n], atol=2e-4, rtol=0
        )
        np.testing.assert_allclose(
            fut_on[0]["global_xy"][:, :n], fut_off[0]["global_xy"][:, :n], atol=2e-4, rtol=0
        )
    assert shapes == {((1, 16), (1, 32)), ((1, 64), (1, 128))}  # sampled at the bucket shapes


def test_a_batch_across_buckets_gets_a_shape_that_holds_it():
    """The two WOMD scenes (71 agents / 212 map elements and 189 / 125) fall in different buckets;
    a batch of both needs 189 agents AND 212 map elements, which neither bucket holds: the batch
    is padded to the caps (it used to raise in the evaluation sampler)."""
    b = buckets.choose([71, 189], [212, 125], (192, 256), 4)
    assert b.shapes == ((128, 256), (192, 128))
    assert b.shape_for(71, 212) == (128, 256) and b.shape_for(189, 125) == (192, 128)
    assert b.shape_for(189, 212) == (192, 256)
    with pytest.raises(ValueError, match="fits no bucket"):
        b.shape_for(193, 10)


def _recapped(rec: dict, small: SceneSizes, big: SceneSizes) -> dict:
    """``rec`` (padded to ``small``) re-padded to the larger caps of ``big``."""
    out = dict(rec)
    pad = empty_record(big)
    for name, axis in buckets._axes():
        v = np.array(pad[name])
        n = small.max_agents if axis == "agents" else small.max_map_elements
        v[:n] = np.asarray(rec[name])
        out[name] = v
    out["agent_ids"] = list(rec["agent_ids"]) + [""] * (big.max_agents - small.max_agents)
    return out


@pytest.fixture(scope="module")
def big_val_shards(mixed_real_shards, tmp_path_factory):
    """The scenes of ``mixed_real_shards`` re-padded to caps 128 / 256 as a val split (what
    ``data_prep av2 --split val`` writes by default: caps above ``Config.data``)."""
    import dataclasses

    from test_eval import write_variants

    small = data.ShardDataset(mixed_real_shards)
    big_sizes = dataclasses.replace(small.sizes, max_agents=128, max_map_elements=256)
    variants = {r["scenario_id"]: _recapped(r, small.sizes, big_sizes) for r in small.records()}
    return write_variants(variants, tmp_path_factory.mktemp("big"), big_sizes)

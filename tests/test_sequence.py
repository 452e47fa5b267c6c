"""Seq-Diffuser (reference-notes §11): sequence inputs against hand computations, parameter counts,
both representations through the same train step and sampler, degree propagation and manifest
mismatch errors."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _scenes import fields_with_inputs, parity_record
from flax import nnx

from epd_jax import data, features, geometry, polynomials, sampler, train
from epd_jax import model as model_lib
from epd_jax.config import Config, ModelConfig, replace
from epd_jax.postprocess import PostprocessConfig, postprocess
from epd_jax.schema import SCHEMA_VERSION, SceneSizes, empty_record


def _flat_embedding_params(d, h1, h=128):
    """Linear(d->h1), LayerNorm(h1), Linear(h1->h), head LayerNorm(h) + Linear(h->h)."""
    return (d * h1 + h1) + 2 * h1 + (h1 * h + h) + 2 * h + (h * h + h)


def _count(cfg: ModelConfig) -> int:
    return model_lib.count_params(nnx.eval_shape(lambda: model_lib.EPDiffuser(cfg, nnx.Rngs(0))))


def test_parameter_counts():
    assert _count(ModelConfig(representation="sequence")) == 2_158_392
    # reference-notes §8/§11: the polynomial total minus the four swapped modules plus their replacements
    swapped = 351_488 + 418_432 + 217_600 + 18_316
    flat = sum(_flat_embedding_params(d, 128) for d in (98, 120, 18))
    out_head = 128 * 128 + 128 + 2 * 128 + 128 * 120 + 120
    assert 3_000_780 - swapped + flat + out_head == 2_158_392
    wide = sum(_flat_embedding_params(d, 1600) for d in (98, 120, 18))
    assert (
        _count(ModelConfig(representation="sequence", seq_embed_hidden=1600))
        == 2_158_392 - flat + wide
        == 3_084_280
    )
    assert _count(ModelConfig()) == 3_000_780  # the polynomial model is untouched


# ---------------------------------------------------------------------------------------------
# Features
# ---------------------------------------------------------------------------------------------


def test_sequence_inputs_hand_case():
    rec = parity_record("S2")
    inp = features.model_inputs(rec, "sequence")
    a, m = rec["agent_x"].shape[0], rec["map_cps"].shape[0]
    assert inp["hist_input"].shape == (a, 98) and inp["x0"].shape == (a, 120)
    assert inp["map_input"].shape == (m, 18)
    poly = features.model_inputs(rec)
    for k in ("agent_pos", "agent_heading", "agent_current", "loss_mask", "agent_type"):
        np.testing.assert_array_equal(inp[k], poly[k])
    for i in range(a):
        ox, oy, th = rec["agent_x"][i, -1, :3]
        c, s = np.cos(th), np.sin(th)

        def local(p):  # R(theta)^T (p - o), written out
            dx, dy = p[..., 0] - ox, p[..., 1] - oy
            return np.stack([c * dx + s * dy, -s * dx + c * dy], -1)

        hx, hm = local(rec["agent_x"][i, :, :2]), rec["agent_x_mask"][i]
        want_h = np.zeros((49, 2))
        for k in range(1, 50):
            if hm[k] and hm[k - 1]:
                want_h[k - 1] = hx[k] - hx[k - 1]
        np.testing.assert_allclose(inp["hist_input"][i].reshape(49, 2), want_h, atol=1e-4)
        fy = local(rec["agent_y"][i, :, :2])
        if inp["loss_mask"][i]:  # fully observed future: cumulative sum recovers the GT
            np.testing.assert_allclose(np.cumsum(inp["x0"][i].reshape(60, 2), 0), fy, atol=1e-3)
            np.testing.assert_allclose(inp["x0"][i, :2], fy[0], atol=1e-4)  # d_1 = p_1 - 0
    # unobserved history steps give zero displacements
    i = int(np.argmin(rec["agent_x_mask"].sum(1)))
    gap = ~(rec["agent_x_mask"][i, 1:] & rec["agent_x_mask"][i, :-1])
    assert gap.any() and np.all(inp["hist_input"][i].reshape(49, 2)[gap] == 0)


def test_sequence_inputs_of_a_shorter_logged_future_are_padded_to_the_model():
    """Homogenized WOMD logs 41 of the 60 future steps (scored, not trained on): the sequence x0
    is the 41 logged displacements then zeros, so the sampler's inputs have the model's shape
    (a sequence model's WOMD evaluation failed on the (A, 82) x0 before, session 11)."""
    from epd_jax import representation

    rec = parity_record("S2")
    short = dict(rec, agent_y=rec["agent_y"][:, :41], agent_y_mask=rec["agent_y_mask"][:, :41])
    full = features.sequence_inputs(rec)["x0"]
    got = representation.of(ModelConfig(representation="sequence")).inputs(short)["x0"]
    assert got.shape == full.shape == (rec["agent_x"].shape[0], 120)
    np.testing.assert_array_equal(got[:, :82], full[:, :82])
    assert np.all(got[:, 82:] == 0) and np.any(full[:, 82:] != 0)
    assert features.sequence_inputs(short)["x0"].shape[1] == 82  # without fut_steps: as logged
    with pytest.raises(ValueError, match="logs 60 future steps, more than 41"):
        features.sequence_inputs(rec, fut_steps=41)


def test_arc_length_resampling_closed_form():
    # Straight cubic with non-uniform speed (cps 0, 1, 2, 10 along a 30 degree line): the
    # arc-length points are equidistant on the segment while tau-uniform points are not.
    u = np.array([np.cos(np.pi / 6), np.sin(np.pi / 6)])
    origin = np.array([3.0, -2.0])
    ctrl = (origin + np.array([0.0, 1.0, 2.0, 10.0])[:, None] * u)[None]  # (1, 4, 2)
    pts, ref, head = features.resample_centreline(ctrl, 10)
    want = origin + np.linspace(0, 10, 10)[:, None] * u
    np.testing.assert_allclose(pts[0], want, atol=1e-9)
    np.testing.assert_allclose(ref[0], origin + 5 * u, atol=1e-9)
    assert head[0] == pytest.approx(np.pi / 6)
    tau_pts = polynomials.evaluate(ctrl, polynomials.basis(3, np.linspace(0, 1, 10)))
    assert np.abs(tau_pts - pts).max() > 0.5  # the resampling is not tau-uniform
    # Quarter circle of radius 10 (cubic approximation): chord lengths between the 10 points are
    # equal (equal arcs), and the element-frame map input of a scene record sums to the chord.
    kappa = 0.5523
    q = 10 * np.array([[1, 0], [1, kappa], [kappa, 1], [0, 1]], float)[None]
    pts, ref, head = features.resample_centreline(q, 10)
    chords = np.linalg.norm(np.diff(pts[0], axis=0), axis=-1)
    np.testing.assert_allclose(chords, chords.mean(), rtol=2e-3)
    np.testing.assert_allclose(ref[0], 10 * np.array([np.sqrt(0.5), np.sqrt(0.5)]), atol=2e-2)
    assert head[0] == pytest.approx(3 * np.pi / 4, abs=2e-3)
    # jnp and numpy agree
    jp, jr, jh = features.resample_centreline(jnp.asarray(q, jnp.float32), 10)
    np.testing.assert_allclose(np.asarray(jp), pts, atol=1e-4)


def test_map_input_is_element_frame_displacements():
    rec = parity_record("S2")
    inp = features.model_inputs(rec, "sequence")
    pts, ref, head = features.resample_centreline(rec["map_cps"][:, 2], 10)
    np.testing.assert_allclose(inp["map_pos"], ref, atol=1e-5)
    loc = geometry.to_frame(pts, ref[:, None], head[:, None])
    np.testing.assert_allclose(inp["map_input"].reshape(-1, 9, 2), np.diff(loc, axis=1), atol=1e-4)
    with pytest.raises(ValueError, match="unknown representation"):
        features.model_inputs(rec, "spline")


# ---------------------------------------------------------------------------------------------
# Both representations through the same train step and sampler (tiny configs)
# ---------------------------------------------------------------------------------------------

TINY = replace(
    Config(),
    **{
        "model.hidden": 16,
        "model.num_heads": 2,
        "model.num_freq_bands": 4,
        "model.num_encoder_layers": 0,
        "model.num_denoiser_layers": 1,
        "model.dropout": 0.0,
        "train.lr": 3e-3,
        "train.warmup_epochs": 0,
        "train.epochs": 100,
        "train.steps_per_epoch": 1,
    },
)


def _random_model(mcfg, seed=0):
    """Abstract model filled with random parameters (no eager init: op dispatch is slow on CPU)."""
    gd, st = nnx.split(nnx.eval_shape(lambda: model_lib.EPDiffuser(mcfg, nnx.Rngs(0))))
    rng = np.random.default_rng(seed)
    st = jax.tree.map(lambda x: jnp.asarray(rng.normal(0, 0.1, x.shape).astype(x.dtype)), st)
    return nnx.merge(gd, st)


def _setup(representation):
    cfg = replace(TINY, **{"model.representation": representation})
    recs = [parity_record("S2"), parity_record("S1", 7, 20)]
    batch = fields_with_inputs(recs, cfg.model)
    model = _random_model(cfg.model)
    gd, _, _ = train.split_model(model)
    tx = train.make_optimizer(cfg.train, 1)
    state = train.init_state(model, tx, cfg)
    return cfg, batch, gd, tx, state


def test_sequence_trains_and_samples():
    """The Seq-Diffuser through the production update step and sampler (compiled, tiny)."""
    cfg, batch, gd, tx, state = _setup("sequence")
    assert batch["x0"].shape == (2, 7, 120)
    step = train.make_train_step(gd, tx, cfg)
    dev = jax.device_put(batch)
    train_batch = {k: v for k, v in dev.items() if k not in ("global_origin", "global_theta")}
    p0 = jax.tree.map(np.asarray, state.params)
    losses = []
    for _ in range(3):
        state, m = step(state, train_batch, jax.random.key(0))
        losses.append(float(m["loss"]))
    assert all(np.isfinite(losses)) and float(m["loss_agents"]) == 10.0
    moved = [
        np.abs(np.asarray(a) - b).max()
        for a, b in zip(jax.tree.leaves(state.params), jax.tree.leaves(p0))
    ]
    assert max(moved) > 0
    fn = sampler.make_sample_fn(gd, cfg, num_samples=2, ddim_steps=2)
    out = jax.device_get(fn(state, dev, jax.random.key(1)))
    assert out["x0"].shape == (2, 2, 7, 120) and "cps" not in out
    assert out["traj_global"].shape == (2, 2, 7, 60, 2)
    traj = np.cumsum(out["x0"].reshape(2, 2, 7, 60, 2), axis=-2)
    np.testing.assert_allclose(out["traj_agent"], traj, rtol=1e-5, atol=1e-4)
    vel = np.diff(np.concatenate([np.zeros_like(traj[..., :1, :]), traj], -2), axis=-2) / 0.1
    np.testing.assert_allclose(out["vel_agent"], vel, rtol=1e-4, atol=1e-3)
    th = batch["agent_heading"][0][None, :, None]
    np.testing.assert_allclose(  # scene frame = R(theta_a) p + o_a
        out["traj_scene"][0, ..., 0],
        np.cos(th) * traj[0, ..., 0]
        - np.sin(th) * traj[0, ..., 1]
        + batch["agent_pos"][0][None, :, None, 0],
        rtol=1e-4,
        atol=1e-2,
    )
    fut = postprocess(
        out["traj_agent"][0],
        None,
        batch["agent_pos"][0],
        batch["agent_heading"][0],
        np.zeros(2, np.float32),
        np.float32(0),
        PostprocessConfig(heading_source="finite_difference"),
    )
    assert fut.global_xy.shape == (2, 7, 60, 2)


@pytest.mark.parametrize("representation", ["polynomial", "sequence"])
def test_same_code_path_shapes(representation):
    """Both variants through the same update, validation and sampler functions (traced only; the
    polynomial ones are compiled and run in test_train / test_sampler)."""
    cfg, batch, gd, tx, state = _setup(representation)
    x = cfg.model.x_dim
    assert x == {"polynomial": 12, "sequence": 120}[representation]
    train_batch = {k: v for k, v in batch.items() if k not in ("global_origin", "global_theta")}
    new, m = jax.eval_shape(
        train.make_train_step(gd, tx, cfg), state, train_batch, jax.random.key(0)
    )
    assert m["loss"].shape == ()
    out = jax.eval_shape(
        sampler.make_sample_fn(gd, cfg, 2, 2, jit=False), state, batch, jax.random.key(1)
    )
    assert out["x0"].shape == (2, 2, 7, x) and out["traj_agent"].shape == (2, 2, 7, 60, 2)
    assert ("cps" in out) == (representation == "polynomial")
    mon = features.stack_fields([parity_record("S2")], monitor=True, frames=False)
    res = jax.eval_shape(
        train.make_eval_step(gd, cfg), state.params, state.rest, mon, jax.random.key(2)
    )
    assert res["ade_sum"].shape == ()


def test_inputs_of_the_other_representation_are_refused():
    cfg = replace(TINY.model, representation="sequence")
    gd, state = nnx.split(nnx.eval_shape(lambda: model_lib.EPDiffuser(cfg, nnx.Rngs(0))))
    poly_inputs = features.model_inputs(parity_record("S2"))
    with pytest.raises(ValueError, match="SequenceEmbedding: expected 18 inputs"):
        jax.eval_shape(
            lambda st, inp: nnx.merge(gd, st).encode(inp, deterministic=True), state, poly_inputs
        )


# ---------------------------------------------------------------------------------------------
# Degrees: prep sizes -> record -> model input sizes; shard / config mismatch
# ---------------------------------------------------------------------------------------------


def _degree_record(sizes: SceneSizes) -> dict:
    """A record of ``sizes`` from parity scene S2, its history / future / map polynomials refitted
    (least squares on the observed positions / the stored cubic) at the sizes' degrees: what a
    prep run at those degrees would store."""
    src = parity_record("S2")
    rec = empty_record(sizes)
    a, m = src["agent_x"].shape[0], src["map_cps"].shape[0]
    for k in (
        "agent_valid",
        "agent_type",
        "agent_x",
        "agent_y",
        "agent_x_mask",
        "agent_y_mask",
        "agent_time_window",
    ):
        rec[k][:a] = src[k]
    for k in ("map_valid", "map_type"):
        rec[k][:m] = src[k]

    def fit(points, degree, taus):
        b = polynomials.basis(degree, taus)
        return np.linalg.lstsq(b, points, rcond=None)[0]

    th = np.linspace(0, 1, sizes.hist_steps)
    tf = np.linspace(0, 1, sizes.fut_steps + 1)[1:]
    for i in range(a):
        rec["agent_cps_hist"][i] = fit(src["agent_x"][i, :, :2], sizes.hist_degree, th)
        rec["agent_cps_fut"][i] = fit(src["agent_y"][i, :, :2], sizes.fut_degree, tf)
    dense = np.linspace(0, 1, 50)
    for j in range(m):
        for b in range(3):
            pts = polynomials.evaluate(src["map_cps"][j, b], polynomials.basis(3, dense))
            rec["map_cps"][j, b] = fit(pts, sizes.map_degree, dense)
    return rec


def test_degree_change_propagates_and_mismatch_is_an_error(tmp_path):
    sizes = SceneSizes(max_agents=8, max_map_elements=24, hist_degree=4, fut_degree=7, map_degree=2)
    rec = _degree_record(sizes)
    inp = features.model_inputs(rec)
    assert inp["hist_input"].shape == (8, 8) and inp["x0"].shape == (8, 14)
    assert inp["map_input"].shape == (24, 4)
    good = replace(TINY.model, hist_degree=4, fut_degree=7, map_degree=2)
    assert (good.hist_input_dim, good.x_dim, good.map_input_dim) == (8, 14, 4)

    def fwd(mcfg, inputs):
        gd, state = nnx.split(nnx.eval_shape(lambda: model_lib.EPDiffuser(mcfg, nnx.Rngs(0))))

        def run(st, i):
            mdl = nnx.merge(gd, st)
            enc = mdl.encode(i, deterministic=True)
            return mdl.denoise(
                enc, jnp.zeros((2, 8, mcfg.x_dim)), jnp.ones((2, 8), jnp.int32), deterministic=True
            )

        return jax.eval_shape(run, state, inputs)  # traced only: no compile

    assert fwd(good, inp).shape == (2, 8, 14)
    with pytest.raises(ValueError, match="FourierEmbedding: expected"):
        fwd(TINY.model, inp)  # degrees 5/6/3
    # A shard manifest written with these sizes is refused by a default-degree config, naming
    # every mismatching degree, and accepted by the matching one.
    manifest = {"schema_version": SCHEMA_VERSION, "sizes": sizes.to_dict()}
    cfg_bad = replace(Config(), data=sizes)
    with pytest.raises(data.ManifestMismatchError) as e:
        data.check_manifest(manifest, cfg_bad, "shards/manifest.json")
    msg = str(e.value)
    assert "shards/manifest.json" in msg
    for key in ("hist_degree", "fut_degree", "map_degree"):
        assert f"sizes.{key}" in msg
    data.check_manifest(manifest, replace(Config(), data=sizes, model=good))

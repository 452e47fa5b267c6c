"""Loss maths, LR schedule, optimizer groups, the jitted update, overfitting and exact resume."""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _scenes import parity_record
from flax import nnx

from epd_jax import checkpoint, diffusion, features, train
from epd_jax import model as model_lib
from epd_jax.config import Config, TrainConfig, replace
from experiments.tools.overfit import TEST_SETTING

# ---------------------------------------------------------------------------------------------
# Pure maths (no network)
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "epoch,lr",
    [
        (0, 5e-5),
        (1, 1e-4),
        (9, 5e-4),
        (10, 5.0e-4),
        (20, 4.59e-4),
        (30, 3.49e-4),
        (37, 2.50e-4),
        (50, 7.84e-5),
        (60, 6.75e-6),
        (63, 4.33e-7),
    ],
)
def test_epoch_lr_matches_logged_values(epoch, lr):
    """reference-notes §7 / §13: warmup lr (e + 1) / 10, then cosine to 1e-8 over 54 epochs."""
    sched = train.make_lr_schedule(TrainConfig(), steps_per_epoch=6248)
    for step in (epoch * 6248, epoch * 6248 + 6247):  # constant within the epoch
        np.testing.assert_allclose(float(sched(step)), lr, rtol=5e-3)


def test_step_granularity_interpolates():
    tcfg = TrainConfig(schedule_granularity="step")
    sched = train.make_lr_schedule(tcfg, steps_per_epoch=10)
    np.testing.assert_allclose(float(sched(5)), 5e-4 * (0.1 + 0.1 * 0.5), rtol=1e-5)
    # Between the last warmup epoch and the first cosine epoch the LR stays at its peak; never above.
    lrs = np.array([float(sched(c)) for c in range(0, 640)])
    assert lrs.max() <= 5e-4 * (1 + 1e-6)
    np.testing.assert_allclose(lrs[90:101], 5e-4, rtol=1e-5)
    np.testing.assert_allclose(
        lrs[::10], [float(train.epoch_lr(e, tcfg)) for e in range(64)], rtol=1e-5
    )
    with pytest.raises(ValueError, match="granularity"):
        train.make_lr_schedule(TrainConfig(schedule_granularity="batch"), 10)


def test_cumulative_noise_sq_equals_matrix_form():
    rng = np.random.default_rng(0)
    eps_hat, eps = rng.normal(size=(2, 5, 12)), rng.normal(size=(2, 5, 12))
    l6 = np.kron(np.tril(np.ones((6, 6))), np.eye(2))  # (L6 kron I2) on interleaved vectors
    ref = np.sum(((eps_hat - eps) @ l6.T) ** 2, axis=-1)
    np.testing.assert_allclose(
        train.cumulative_noise_sq(jnp.asarray(eps_hat), jnp.asarray(eps)), ref, rtol=1e-5
    )


def test_reduce_loss_is_over_all_masked_agents():
    sq = jnp.asarray([[12.0, 24.0, 99.0], [36.0, 0.0, 0.0]])
    mask = jnp.asarray([[1.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
    # (12 + 24 + 36) / (12 * 3) = 2, not the mean of per-scene means (1.5 and 3).
    np.testing.assert_allclose(float(train.reduce_loss(sq, mask, 12)), 2.0)
    assert float(train.reduce_loss(sq, jnp.zeros_like(mask), 12)) == 0.0


class _ZeroModel:
    """Stand-in network predicting eps_hat = 0 (records what it was given)."""

    def encode(self, inputs, *, deterministic, rngs=None):
        return None

    def denoise(self, enc, x_t, t, *, deterministic, rngs=None):
        self.t = t
        return jnp.zeros_like(x_t)


def test_scene_loss_terms_zero_predictor():
    """With eps_hat = 0 the loss is E|cumsum eps|^2 / 12 = (1 + ... + 6) / 6 = 3.5; t is drawn per
    agent in [1, 999]."""
    cfg = Config()
    sched = diffusion.make_schedule(cfg.diffusion)
    a = 4000
    inputs = {"x0": jnp.ones((a, 12)), "loss_mask": jnp.ones((a,), bool)}
    m = _ZeroModel()
    terms = train.scene_loss_terms(m, inputs, jax.random.key(0), sched, cfg)
    assert m.t.shape == (1, a)
    t = np.asarray(m.t)
    assert t.min() >= 1 and t.max() <= 999 and len(np.unique(t)) > 900
    loss = float(train.reduce_loss(terms["sq"], terms["mask"], 12))
    np.testing.assert_allclose(loss, 3.5, rtol=0.03)


class _RecordingZeroModel(_ZeroModel):
    def denoise(self, enc, x_t, t, *, deterministic, rngs=None):
        self.t, self.x_t = t, x_t
        return jnp.zeros_like(x_t)


def _zero_output_terms(cfg, x0, key):
    """Training terms of a zero-output network on (A, X) x0, with what it saw: (terms, sqrt(abar_t),
    sqrt(1 - abar_t), x_t), the last three (A, 1) / (A, X) float64 numpy."""
    sched = diffusion.make_schedule(cfg.diffusion)
    m = _RecordingZeroModel()
    terms = train.scene_loss_terms(
        m, {"x0": x0, "loss_mask": jnp.ones((x0.shape[0],), bool)}, key, sched, cfg
    )
    t = np.asarray(m.t)[0]
    sa = np.asarray(sched.sqrt_alphas_cumprod, np.float64)[t][:, None]
    s1a = np.asarray(sched.sqrt_one_minus_alphas_cumprod, np.float64)[t][:, None]
    return terms, sa, s1a, np.asarray(m.x_t, np.float64)[0]


@pytest.mark.parametrize("scale", [1.0, 4.0])
def test_x0_scale_diffuses_scaled_displacements(scale):
    """With ``model.x0_scale = s`` the network sees x_t = sqrt(abar) x0 / s + sqrt(1 - abar) eps and
    the one-step estimate is back in metres: with eps_hat = 0, x0_hat = s x_t / sqrt(abar)."""
    cfg = replace(Config(), **{"model.x0_scale": scale})
    x0 = jnp.asarray(np.random.default_rng(0).normal(8.0, 5.0, (4000, 12)), jnp.float32)
    terms, sa, s1a, x_t = _zero_output_terms(cfg, x0, jax.random.key(1))
    eps = (x_t - sa * np.asarray(x0) / scale) / s1a  # must be standard normal
    assert abs(eps.mean()) < 0.02 and abs(eps.std() - 1.0) < 0.02
    np.testing.assert_allclose(terms["x0_hat"], scale * x_t / sa, rtol=1e-4, atol=1e-3)


def test_noise_draws_share_the_encoder_and_average_the_loss():
    """``train.noise_draws = K``: the denoiser gets (K, A) steps and (K, A, X) samples drawn
    independently per draw and agent, the encoder runs once, and sq is the mean over draws of each
    draw's cumulative squared error (checked in float64 from what the network saw)."""
    k, a = 5, 400
    cfg = replace(Config(), **{"train.noise_draws": k})
    sched = diffusion.make_schedule(cfg.diffusion)
    x0 = jnp.asarray(np.random.default_rng(4).normal(2.0, 3.0, (a, 12)), jnp.float32)

    class Counting(_RecordingZeroModel):
        encodes = 0

        def encode(self, inputs, *, deterministic, rngs=None):
            Counting.encodes += 1
            return None

    m = Counting()
    terms = train.scene_loss_terms(
        m, {"x0": x0, "loss_mask": jnp.ones((a,), bool)}, jax.random.key(5), sched, cfg
    )
    assert Counting.encodes == 1 and m.t.shape == (k, a) and m.x_t.shape == (k, a, 12)
    t = np.asarray(m.t)
    assert t.min() >= 1 and t.max() <= 999
    assert np.mean(t[0] == t[1]) < 0.01  # independent draws, not one t per agent repeated
    sa = np.asarray(sched.sqrt_alphas_cumprod, np.float64)[t][..., None]
    s1a = np.asarray(sched.sqrt_one_minus_alphas_cumprod, np.float64)[t][..., None]
    eps = (np.asarray(m.x_t, np.float64) - sa * np.asarray(x0, np.float64)) / s1a
    assert (
        abs(eps.std() - 1.0) < 0.02 and abs(np.corrcoef(eps[0].ravel(), eps[1].ravel())[0, 1]) < 0.1
    )
    per_draw = (np.cumsum(eps.reshape(k, a, 6, 2), axis=2) ** 2).sum((2, 3))  # (K, A)
    np.testing.assert_allclose(terms["sq"], per_draw.mean(0), rtol=2e-3, atol=2e-3)
    assert terms["x0_hat"].shape == (a, 12)


def test_one_noise_draw_is_the_original_draw():
    """K = 1 keeps the original's draws: t = randint(split(key, 4)[0], (A,), 1, 1000) and
    eps = normal(split(key, 4)[1], (1, A, X))."""
    a = 50
    cfg = Config()
    assert cfg.train.noise_draws == 1
    sched = diffusion.make_schedule(cfg.diffusion)
    x0 = jnp.asarray(np.random.default_rng(6).normal(0.0, 2.0, (a, 12)), jnp.float32)
    key = jax.random.key(8)
    m = _RecordingZeroModel()
    train.scene_loss_terms(m, {"x0": x0, "loss_mask": jnp.ones((a,), bool)}, key, sched, cfg)
    k_t, k_eps, _, _ = jax.random.split(key, 4)
    t = jax.random.randint(k_t, (a,), 1, 1000)
    np.testing.assert_array_equal(np.asarray(m.t), np.asarray(t)[None])
    eps = jax.random.normal(k_eps, (1, a, 12))
    np.testing.assert_array_equal(
        np.asarray(m.x_t), np.asarray(diffusion.q_sample(sched, x0[None], t[None], eps))
    )
    with pytest.raises(ValueError, match="noise_draws"):
        train.scene_loss_terms(
            m,
            {"x0": x0, "loss_mask": jnp.ones((a,), bool)},
            key,
            sched,
            replace(cfg, **{"train.noise_draws": 0}),
        )


def test_v_prediction_loss_and_x0_hat():
    """``model.prediction = "v"``: with a zero output the loss is the cumulative MSE of
    v = sqrt(abar) eps - sqrt(1 - abar) x0 / s, and x0_hat = s sqrt(abar) x_t (zero v)."""
    cfg = replace(Config(), **{"model.prediction": "v", "model.x0_scale": 2.0})
    a = 3000
    x0 = jnp.asarray(np.random.default_rng(2).normal(4.0, 3.0, (a, 12)), jnp.float32)
    terms, sa, s1a, x_t = _zero_output_terms(cfg, x0, jax.random.key(3))
    z0 = np.asarray(x0, np.float64) / 2.0
    eps = (x_t - sa * z0) / s1a
    v = (sa * eps - s1a * z0).reshape(a, 6, 2)
    np.testing.assert_allclose(
        terms["sq"], (np.cumsum(v, axis=1) ** 2).sum((1, 2)), rtol=2e-3, atol=2e-3
    )
    np.testing.assert_allclose(terms["x0_hat"], 2.0 * sa * x_t, rtol=1e-3, atol=2e-3)
    with pytest.raises(ValueError, match="prediction"):
        replace(Config(), **{"model.prediction": "x0"})


def test_one_step_monitor_hand_case():
    cfg = Config()
    x0 = np.zeros((1, 2, 12), np.float32)
    x0[0, 0, 0::2] = 1.0  # +1 m in x per control-point step: c_k = (k, 0), traj(t) = 6 tau (linear)
    tgt = np.zeros((1, 2, 60, 2), np.float32)
    tgt[0, 0, :, 0] = 6.0 * np.arange(1, 61) / 60 + 0.5  # constant 0.5 m offset
    mask = np.ones((1, 2, 60), bool)
    mask[0, 0, 40:] = False  # FDE at the last valid step
    batch = {
        "fut_target": jnp.asarray(tgt),
        "fut_mask": jnp.asarray(mask),
        "is_focal": jnp.asarray([[True, False]]),
    }
    out = train.one_step_monitor(jnp.asarray(x0), batch, cfg)
    np.testing.assert_allclose(
        [float(out["ade_sum"]), float(out["fde_sum"]), float(out["focal"])],
        [0.5, 0.5, 1.0],
        rtol=1e-5,
    )


# ---------------------------------------------------------------------------------------------
# The jitted update on a tiny network (one compile for the whole module)
# ---------------------------------------------------------------------------------------------

# The overfit setting of experiments.tools.overfit (width 64, 4 bands, one denoiser layer, 64 noise
# draws per agent and step, lr 5e-3, b2 0.99, cosine over 1000 steps), shared by this module's
# tests.
TINY = replace(Config(), **{**TEST_SETTING, "train.epochs": 1000})


@pytest.fixture(scope="module")
def setup():
    model = model_lib.EPDiffuser(TINY.model, nnx.Rngs(0))
    gd, _, _ = train.split_model(model)
    tx = train.make_optimizer(TINY.train, 1)
    batch = features.stack_fields([parity_record("S2"), parity_record("S1", 7, 20)], frames=False)
    batch = jax.device_put(batch)
    step = train.make_train_step(gd, tx, TINY)

    def fresh():
        return train.init_state(model_lib.EPDiffuser(TINY.model, nnx.Rngs(0)), tx, TINY)

    return step, fresh, batch


def test_decay_mask_groups(setup):
    _, fresh, _ = setup
    mask = train.decay_mask(fresh().params)
    named = {jax.tree_util.keystr(p): v for p, v in jax.tree_util.tree_leaves_with_path(mask)}
    assert named["['denoiser']['output_layer']['lin1']['kernel'].value"]
    assert named["['encoder']['x_a_emb']['w1'].value"]
    for k, v in named.items():
        if any(s in k for s in ("bias", "scale", "freqs", "embedding")):
            assert not v, k


def test_update_step_runs(setup):
    step, fresh, batch = setup
    state = fresh()
    p0 = jax.tree.map(np.asarray, state.params)
    new, metrics = step(state, batch, jax.random.key(0))
    assert int(new.step) == 1 and int(metrics["step"]) == 0
    assert all(
        np.isfinite(float(metrics[k])) for k in ("loss", "l2_grads", "l2_params", "l2_updates")
    )
    assert float(metrics["loss_agents"]) == 10.0  # 3 + 7 fully observed, current agents
    np.testing.assert_allclose(float(metrics["lr"]), 5e-3, rtol=1e-4)
    moved = [
        np.abs(np.asarray(a) - b).max()
        for a, b in zip(jax.tree.leaves(new.params), jax.tree.leaves(p0))
    ]
    assert max(moved) > 0


def test_overfits_two_scenes(setup):
    """The issue's target: two scenes, 1000 steps (random t and eps every step), and the mean
    training loss of the last 100 steps falls below a tenth of the zero-prediction loss (3.5).

    What makes it reachable is the gradient noise, not the width: at one (t, eps) draw per agent
    (10 loss agents) every width, band count, depth and lr tried plateaued at 1.7; 64 draws per
    agent per step sharing one encoder pass (``train.noise_draws``) reach 0.27 / 0.28 / 0.31 for
    init seeds 0 / 1 / 2 (``python -m experiments.tools.overfit``; BENCHMARKS "Overfitting two
    scenes"). The loss at t = 1 stays near 2 (x_t would have to be resolved to 0.01 of its
    noise), so this mean cannot go much lower in 1000 steps."""
    step, fresh, batch = setup
    state = fresh()
    key = jax.random.key(1)
    losses = []
    for _ in range(1000):
        state, m = step(state, batch, key)
        losses.append(m["loss"])
    losses = np.asarray(jax.device_get(losses))
    first, tail = float(losses[:10].mean()), float(losses[-100:].mean())
    assert first > 3.0, first  # starts at (or above) the zero-prediction loss
    assert tail < 0.1 * 3.5, (first, tail)


def test_resume_matches_uninterrupted(setup, tmp_path):
    """3 + (save, restore into an abstract target, continue) 3 steps == 6 steps, bit for bit."""
    step, fresh, batch = setup
    key = jax.random.key(7)
    state = fresh()
    for _ in range(6):
        state, _ = step(state, batch, key)
    ref = jax.tree.map(np.asarray, state.params)

    state = fresh()
    for _ in range(3):
        state, _ = step(state, batch, key)
    with checkpoint.Checkpointer(tmp_path / "ck") as ck:
        ck.save(3, state, cursor={"epoch": 0, "shard": 0, "offset": 6, "seed": 2024})
    del state
    abstract = jax.eval_shape(fresh)
    with checkpoint.Checkpointer(tmp_path / "ck") as ck:
        state, cursor, _ = ck.restore(abstract)
    assert int(state.step) == 3 and cursor["offset"] == 6
    # Restored arrays are committed to the device, the fixture's fresh ones are not: a different
    # jit cache key and a second ~20 s compile of the same step. The values go through unchanged.
    state = jax.tree.map(lambda x: jnp.asarray(np.asarray(x)), state)
    for _ in range(3):
        state, _ = step(state, batch, key)
    for a, b in zip(jax.tree.leaves(state.params), jax.tree.leaves(ref)):
        np.testing.assert_array_equal(np.asarray(a), b)


def test_micro_batch_accumulation_matches_full_batch(setup):
    """lax.scan over 1-scene chunks with summed gradients == the vmapped full batch. Plain SGD so
    that the parameter change is linear in the gradient (Adam's first step is ~lr sign(g), which
    flips on float-noise-sized gradient entries)."""
    import optax

    _, fresh, batch = setup
    # Narrower than TINY (two compiles here) but with several noise draws per agent.
    cfg = replace(TINY, **{"model.hidden": 32, "model.num_freq_bands": 2, "train.noise_draws": 3})
    gd, _, _ = train.split_model(model_lib.EPDiffuser(cfg.model, nnx.Rngs(0)))
    tx = optax.sgd(1.0)
    full = train.make_train_step(gd, tx, cfg)
    chunked = train.make_train_step(gd, tx, cfg, micro_batch=1)
    init = lambda: train.init_state(model_lib.EPDiffuser(cfg.model, nnx.Rngs(0)), tx, cfg)
    p0 = jax.tree.map(np.asarray, init().params)
    key = jax.random.key(11)
    a, ma = full(init(), batch, key)
    b, mb = chunked(init(), batch, key)
    np.testing.assert_allclose(float(ma["loss"]), float(mb["loss"]), rtol=1e-5)
    np.testing.assert_allclose(float(ma["l2_grads"]), float(mb["l2_grads"]), rtol=1e-4)
    assert float(mb["loss_agents"]) == 10.0
    for x, y, z in zip(jax.tree.leaves(a.params), jax.tree.leaves(b.params), jax.tree.leaves(p0)):
        ga, gb = z - np.asarray(x), z - np.asarray(y)  # = gradients (lr 1)
        np.testing.assert_allclose(ga, gb, rtol=1e-3, atol=1e-5 * max(1.0, np.abs(ga).max()))


# ---------------------------------------------------------------------------------------------
# Ahead-of-time lowering at production shape (compiling is opt-in: minutes on a busy 2-core CPU)
# ---------------------------------------------------------------------------------------------


def _abstract_batch(b, a, m, with_frames):
    """Abstract host batch (``features.stack_fields``) of b scenes at caps a agents / m elements."""
    from epd_jax.schema import SceneSizes, fixed_fields

    spec = fixed_fields(SceneSizes(max_agents=a, max_map_elements=m))
    names = features.INPUT_FIELDS + (features.FRAME_FIELDS if with_frames else ())
    out = {}
    for k in names:
        dtype, shape = spec[k]
        out[k] = jax.ShapeDtypeStruct((b,) + shape, jnp.float32 if dtype == np.float64 else dtype)
    out["map_ref_pos"] = jax.ShapeDtypeStruct((b, m, 2), jnp.float32)
    out["map_ref_heading"] = jax.ShapeDtypeStruct((b, m), jnp.float32)
    return out


def test_aot_production_shapes():
    from epd_jax import sampler

    cfg = Config()
    compile_too = os.environ.get("EPD_AOT_COMPILE") == "1"
    tx = train.make_optimizer(cfg.train, 6248)
    abstract_model = nnx.eval_shape(lambda: model_lib.EPDiffuser(cfg.model, nnx.Rngs(0)))
    gd, _, _ = train.split_model(abstract_model)
    state = jax.eval_shape(
        lambda: train.init_state(model_lib.EPDiffuser(cfg.model, nnx.Rngs(0)), tx, cfg)
    )
    key = jax.eval_shape(lambda: jax.random.key(0))
    step = train.make_train_step(gd, tx, cfg)
    lowered = step.lower(state, _abstract_batch(32, 64, 160, False), key)
    assert "tensor<32x64x12xf32>" in lowered.as_text()  # the batch's x0 at production shape
    sample = sampler.make_sample_fn(gd, cfg, 6, 5)
    lowered_s = sample.lower((state.params, state.rest), _abstract_batch(1, 50, 150, True), key)
    assert "tensor<1x6x50x60x2xf32>" in lowered_s.as_text()  # (B, S, A, T, 2) trajectories
    if compile_too:
        for lo in (lowered, lowered_s):
            compiled = lo.compile()
            assert compiled.memory_analysis() is not None


def test_cli_dry_run_prints_parameter_count(capsys):
    from experiments import train as train_cli

    assert train_cli.main(["--shards", "unused", "--workdir", "unused", "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "parameters: 3000780" in out and '"hidden": 128' in out


def test_named_configs():
    from experiments.configs.base import get_config

    assert get_config("base").model == Config().model
    smoke = get_config("smoke", **{"train.lr": 1e-3})
    assert smoke.model.hidden == 16 and smoke.train.lr == 1e-3 and smoke.train.batch_size == 4
    with pytest.raises(ValueError, match="unknown config"):
        get_config("XL")

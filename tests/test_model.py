"""EPDiffuser on a tiny config: shapes, cached denoiser, symmetries, masks, dropout; features."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from test_parity_model import scene_record

from epd_jax import features, interop
from epd_jax.config import ModelConfig, replace
from epd_jax.model import EPDiffuser, count_params

TINY = replace(ModelConfig(), hidden=16, num_heads=2, num_freq_bands=4, num_denoiser_layers=1)


def random_model(cfg, seed=0):
    """Abstract model filled with random values for every parameter (fast: no eager init)."""
    model = nnx.eval_shape(lambda: EPDiffuser(cfg, nnx.Rngs(0)))
    rng = np.random.default_rng(seed)
    sd = {}
    for k, shape in interop.expected_torch_keys(model).items():
        scale = 0.05 if k.endswith("freqs.weight") else 0.3
        sd[k] = rng.normal(0, scale, shape).astype(np.float32)
    for k in sd:  # ALIAS keys: self-attention layers have one pre-norm under two names
        if "attn_prenorm_x_dst" in k and "pl2a_attn_layers" not in k:
            sd[k] = sd[k.replace("x_dst", "x_src")]
    interop.load_torch_state_dict(model, sd)
    return model


@pytest.fixture(scope="module")
def model():
    return random_model(TINY)


@nnx.jit
def _run(model, inp, x_t, t):
    enc = model.encode(inp, deterministic=True)
    eps = model.denoise(enc, x_t, t, deterministic=True)
    return enc, eps, model.denoise_cached(model.prepare(enc), x_t, t)


def _inputs(rec):
    return jax.tree.map(jnp.asarray, features.model_inputs(rec))


def _noise(a, s=3, seed=0):
    rng = np.random.default_rng(seed)
    x_t = rng.normal(0, 3, (s, a, 12)).astype(np.float32)
    t = rng.integers(1, 1001, (s, a)).astype(np.int32)
    return jnp.asarray(x_t), jnp.asarray(t)


@pytest.fixture(scope="module")
def base(model):
    rec = scene_record("S2")
    x_t, t = _noise(7)
    enc, eps, eps_c = _run(model, _inputs(rec), x_t, t)
    return rec, x_t, t, enc, np.asarray(eps), np.asarray(eps_c)


def test_param_count_default():
    m = nnx.eval_shape(lambda: EPDiffuser(ModelConfig(), nnx.Rngs(0)))
    assert count_params(m) == 3_000_780
    assert count_params(m.encoder) == 1_421_632 and count_params(m.denoiser) == 1_579_148


def test_shapes_finite_and_cached(base):
    _, _, _, enc, eps, eps_c = base
    assert enc.map_tokens.shape == (20, 16) and enc.agent_cond.shape == (7, 16)
    assert enc.r_pl2a.shape == (7, 20, 16) and enc.pl2a_mask.shape == (7, 20)
    assert enc.r_a2a.shape == (7, 7, 16) and enc.a2a_mask.shape == (7, 7)
    assert eps.shape == (3, 7, 12)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(enc))
    assert np.all(np.isfinite(eps))
    # S2: agents 3 and 5 are not current-observed -> no edges at all, still finite outputs.
    pl2a, a2a = np.asarray(enc.pl2a_mask), np.asarray(enc.a2a_mask)
    assert not pl2a[[3, 5]].any() and not a2a[[3, 5]].any() and not a2a[:, [3, 5]].any()
    np.testing.assert_allclose(eps_c, eps, atol=1e-5, rtol=0)


def test_agent_permutation_equivariance(model, base):
    rec, x_t, t, _, eps, _ = base
    perm = np.array([4, 2, 6, 0, 5, 1, 3])
    prec = {k: (v[perm] if k.startswith("agent_") else v) for k, v in rec.items()}
    _, eps_p, _ = _run(model, _inputs(prec), x_t[:, perm], t[:, perm])
    np.testing.assert_allclose(np.asarray(eps_p), eps[:, perm], atol=2e-5, rtol=0)


def _transform_record(rec, theta, offset):
    """Rotates the whole scene by theta and translates it by offset."""
    c, s = np.cos(theta), np.sin(theta)
    rot = np.array([[c, -s], [s, c]], np.float64)

    def pts(p):
        return (p.astype(np.float64) @ rot.T + offset).astype(np.float32)

    out = dict(rec)
    x = rec["agent_x"].astype(np.float64).copy()
    for key, mask_key in (("agent_x", "agent_x_mask"), ("agent_y", "agent_y_mask")):
        v = rec[key].astype(np.float64).copy()
        obs = rec[mask_key]
        v[..., :2] = np.where(obs[..., None], v[..., :2] @ rot.T + offset, 0.0)
        v[..., 2] = np.where(obs, v[..., 2] + theta, 0.0)
        v[..., 3:5] = v[..., 3:5] @ rot.T
        out[key] = v.astype(np.float32)
    del x
    out["agent_cps_hist"] = pts(rec["agent_cps_hist"])
    out["agent_cps_fut"] = pts(rec["agent_cps_fut"])
    out["map_cps"] = pts(rec["map_cps"])
    return out


def test_rigid_motion_invariance(model, base):
    """Agent-frame outputs do not change when the whole scene is rotated and translated. (Agents
    not observed at the current step keep the scene frame as their frame, so their inputs do
    change; reference-notes §2.1. They are excluded here.)"""
    rec, x_t, t, _, eps, _ = base
    moved = _transform_record(rec, 0.7, np.array([35.0, -12.0]))
    cur = rec["agent_x_mask"][:, -1]
    a, b = features.model_inputs(rec), features.model_inputs(moved)
    for k in ("hist_input", "x0"):
        np.testing.assert_allclose(b[k][cur], a[k][cur], atol=1e-3, err_msg=k)
    np.testing.assert_allclose(b["map_input"], a["map_input"], atol=1e-3)
    ea, eb = features.edge_features(a, TINY), features.edge_features(b, TINY)
    for g in ("pl2a", "a2a", "pl2pl"):
        np.testing.assert_array_equal(ea[f"{g}_mask"], eb[f"{g}_mask"])
    _, eps_m, _ = _run(model, _inputs(moved), x_t, t)
    # Non-current agents receive no messages, but their (changed) tokens feed nobody either.
    np.testing.assert_allclose(np.asarray(eps_m)[:, cur], eps[:, cur], atol=2e-3, rtol=1e-3)


@nnx.jit
def _train_mode(model, inp, x_t, t, key):
    """Train-mode (dropout) prediction. (Finite gradients through rows without edges are tested
    per layer in test_layers; the train step's tests take full-model gradients.)"""
    k1, k2 = jax.random.split(key)
    enc = model.encode(inp, deterministic=False, rngs=k1)
    return model.denoise(enc, x_t, t, deterministic=False, rngs=nnx.Rngs(dropout=k2))


def test_dropout_modes(model, base):
    """Dropout is keyed and reproducible (PRNG key or nnx.Rngs) and finite with edgeless rows."""
    rec, x_t, t, _, eps, _ = base
    inp = _inputs(rec)
    with pytest.raises(ValueError, match="needs rngs"):
        model.encode(inp, deterministic=False)
    d1, d2, d3 = (np.asarray(_train_mode(model, inp, x_t, t, jax.random.key(k))) for k in (1, 1, 2))
    np.testing.assert_array_equal(d1, d2)
    assert not np.allclose(d1, d3) and not np.allclose(d1, eps)
    assert np.all(np.isfinite(d1))


# ---------------------------------------------------------------- features


def _brute_cap(in_radius, mode, cap):
    m = in_radius.shape[0]
    out = np.zeros_like(in_radius)
    for i in range(m):
        cand = [j for j in range(m) if in_radius[i, j]]
        if mode == "original":
            keep = [j for j in cand[:cap] if j != i]
        else:
            keep = [j for j in cand if j != i][: cap - 1]
        out[i, keep] = True
    return out


@pytest.mark.parametrize("mode", ["original", "fixed"])
def test_pl2pl_cap_matches_brute_force(mode):
    rng = np.random.default_rng(3)
    m = 40
    pos = rng.uniform(0, 60, (m, 2))
    valid = rng.random(m) < 0.9
    d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    in_radius = (d < 30) & valid[:, None] & valid[None]
    got = features.pl2pl_cap_mask(in_radius, mode, 6)
    np.testing.assert_array_equal(got, _brute_cap(in_radius, mode, 6))
    assert not np.any(np.diag(got))
    counts = got.sum(1)
    if mode == "fixed":
        assert counts.max() == 5
    else:
        assert set(np.unique(counts[counts >= 5])) <= {5, 6} and counts.max() == 6
    with pytest.raises(ValueError, match="unknown pl2pl_cap_mode"):
        features.pl2pl_cap_mask(in_radius, "bogus", 6)


def test_edge_masks_and_loss_mask_hand_case():
    """Four agents on a line: 0 and 1 current, 2 not current, 3 current but 150 m away (strict <),
    4 a padded slot; two map elements 10 m and 200 m from agent 0."""
    a = 5
    x = np.zeros((a, 50, 5), np.float32)
    x[:, -1, 0] = [0.0, 20.0, 5.0, 150.0, 0.0]
    xm = np.ones((a, 50), bool)
    xm[2, -1] = False
    x[2, -1] = 0.0
    ym = np.ones((a, 60), bool)
    ym[1, 30] = False
    cps = np.zeros((2, 3, 4, 2), np.float32)
    cps[0, 2] = [[9, 0], [9.5, 0], [10.5, 0], [11, 0]]
    cps[1, 2] = [[199, 0], [199.5, 0], [200.5, 0], [201, 0]]
    rec = {
        "agent_valid": np.array([1, 1, 1, 1, 0], bool),
        "agent_type": np.array([0, 1, 2, 3, -1]),
        "agent_x": x,
        "agent_y": np.zeros((a, 60, 5), np.float32),
        "agent_x_mask": xm,
        "agent_y_mask": ym,
        "agent_time_window": np.zeros((a, 2), np.float32),
        "agent_cps_hist": np.zeros((a, 6, 2), np.float32),
        "agent_cps_fut": np.zeros((a, 7, 2), np.float32),
        "map_valid": np.array([1, 1], bool),
        "map_cps": cps,
        "map_type": np.array([0, 3]),
    }
    inp = features.model_inputs(rec)
    np.testing.assert_array_equal(inp["agent_current"], [1, 1, 0, 1, 0])
    np.testing.assert_array_equal(inp["loss_mask"], [1, 0, 0, 1, 0])
    np.testing.assert_array_equal(inp["agent_type"], [0, 1, 2, 3, 0])
    np.testing.assert_allclose(inp["map_pos"], [[10, 0], [200, 0]])
    e = features.edge_features(inp, ModelConfig())
    a2a = np.zeros((a, a), bool)
    a2a[0, 1] = a2a[1, 0] = a2a[1, 3] = a2a[3, 1] = True  # 0-3 is exactly 150 m: no edge
    np.testing.assert_array_equal(e["a2a_mask"], a2a)
    pl2a = np.zeros((a, 2), bool)
    pl2a[0, 0] = pl2a[1, 0] = pl2a[3, 0] = pl2a[3, 1] = True  # 3 is 140 / 50 m away
    np.testing.assert_array_equal(e["pl2a_mask"], pl2a)
    np.testing.assert_array_equal(e["pl2pl_mask"], np.zeros((2, 2), bool))  # 190 m apart
    # Feature of map element 0 seen from agent 1 (heading 0): 10 m behind, same heading.
    np.testing.assert_allclose(e["pl2a_feat"][1, 0], [10, -1, 0, 1, 0], atol=1e-6)


def test_every_attention_form_agrees(model):
    """Cached and uncached denoising at 20 samples (projected edges in both) equal each other and
    the first 3 samples equal a 3-sample run (reassociated edge terms uncached)."""
    rec = scene_record("S2")
    x_t, t = _noise(7, s=20, seed=1)
    _, eps20, eps20_c = _run(model, _inputs(rec), x_t, t)
    _, eps3, eps3_c = _run(model, _inputs(rec), x_t[:3], t[:3])
    scale = float(np.max(np.abs(eps20)))
    np.testing.assert_allclose(np.asarray(eps20_c), np.asarray(eps20), atol=1e-5 * scale, rtol=0)
    for got in (eps3, eps3_c):
        np.testing.assert_allclose(
            np.asarray(got), np.asarray(eps20)[:3], atol=1e-5 * scale, rtol=0
        )

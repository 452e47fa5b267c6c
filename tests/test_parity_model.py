"""Parity with the original PyTorch model (shared/data/parity): weights_seed0 imported, eval mode.

Features, edge sets, edge embeddings, map/agent tokens, denoiser intermediates and predicted noise
(t = 500 and 37) of scenes S1 (50 agents, 150 map elements) and S2 (edge cases) must match the
oracle arrays to 1e-4. Dense [dst, src] arrays are gathered at the oracle's ``edge_index``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import shared_path
from flax import nnx

from epd_jax import features, interop
from epd_jax.config import ModelConfig
from epd_jax.model import EPDiffuser

TOL = 1e-4
# (oracle graph name, dense mask/feature prefix, oracle row of the destination, row of the source)
GRAPHS = (("pl2a", 1, 0), ("a2a", 1, 0), ("pl2pl", 1, 0))


def scene_record(name: str, pad_agents: int = 0, pad_map: int = 0) -> dict:
    """Parity scene as a schema record (model fields only), optionally with padded slots."""
    z = np.load(shared_path("data", "parity", f"scene_{name}.npz"))
    a, m = z["agent_x"].shape[0], z["map_mapel_cps"].shape[0]

    def pad(x, n, fill=0):
        return np.concatenate([x, np.full((n,) + x.shape[1:], fill, x.dtype)]) if n else x

    pa, pm = pad_agents, pad_map
    return {
        "agent_valid": pad(np.ones(a, bool), pa, False),
        "agent_type": pad(z["agent_object_type"].astype(np.int32), pa, -1),
        "agent_x": pad(z["agent_x"].astype(np.float32), pa),
        "agent_y": pad(z["agent_y"].astype(np.float32), pa),
        "agent_x_mask": pad(z["agent_timestep_x_mask"].astype(bool), pa, False),
        "agent_y_mask": pad(z["agent_timestep_y_mask"].astype(bool), pa, False),
        "agent_time_window": pad(z["agent_time_window"].astype(np.float32), pa),
        "agent_cps_hist": pad(z["agent_cps_mean"].astype(np.float32), pa),
        "agent_cps_fut": pad(z["agent_cps_mean_fut"].astype(np.float32), pa),
        "map_valid": pad(np.ones(m, bool), pm, False),
        "map_cps": pad(z["map_mapel_cps"].astype(np.float32), pm),
        "map_type": pad(z["map_mapel_type"].astype(np.int32), pm, -1),
    }


@pytest.fixture(scope="module")
def model():
    m = nnx.eval_shape(lambda: EPDiffuser(ModelConfig(), nnx.Rngs(0)))
    interop.load_torch_state_dict(
        m, interop.read_state_dict(shared_path("data", "parity", "weights_seed0.npz"))
    )
    return m


@nnx.jit
def _forward(model, inp, x_t, t):
    """Everything the oracle stores. ``inp``: host-side ``features.model_inputs`` (as in training);
    edge features, encoder and denoiser run here on device. x_t (S, A, 12), t (S, A)."""
    edges = features.edge_features(inp, model.cfg)
    enc_mod, den = model.encoder, model.denoiser
    enc = model.encode(inp, deterministic=True)
    out = {
        "edges": edges,
        "enc": enc._asdict(),
        "x_pl_type_emb": enc_mod.type_pl_emb(inp["map_type"]),
        "x_a_time_emb": enc_mod.x_a_time_emb(inp["time_window"]),
        "x_a_type_emb": enc_mod.type_a_emb(inp["agent_type"]),
        "x_pl_token_pre_attn": enc_mod.map_tokens_pre_attn(inp),
        "r_pl2pl": enc_mod.r_pl2pl_emb(edges["pl2pl_feat"]),
    }
    te = den.step_embedding(t)
    se = den.sample_embed(x_t, [te])
    y = se + enc.agent_cond[None]
    out.update(t_embed=te, sample_embed=se)
    for l in range(len(den.pl2a_attn_layers)):
        y = den.pl2a_attn_layers[l](y, enc.r_pl2a, enc.pl2a_mask, x_src=enc.map_tokens)
        out[f"pl2a_{l}"] = y
        y = den.a2a_attn_layers[l](y, enc.r_a2a, enc.a2a_mask)
        out[f"a2a_{l}"] = y
    out["eps_steps"] = den.output_layer(y)
    out["eps"] = model.denoise(enc, x_t, t, deterministic=True)
    out["eps_cached"] = model.denoise_cached(model.prepare(enc), x_t, t)
    return out


# S2 is padded to S1's sizes: one compilation serves both scenes, and S2 doubles as the padding-
# invariance test (extra masked agents / map elements must change no valid output).
SIZES = {"S1": (50, 150), "S2": (7, 20)}
TS = (500, 37)


@pytest.fixture(scope="module", params=["S1", "S2"])
def case(request, model):
    name = request.param
    a, m = SIZES[name]
    oracle = dict(np.load(shared_path("data", "parity", f"oracle_{name}.npz")))
    rec = scene_record(name, pad_agents=50 - a, pad_map=150 - m)
    inp = features.model_inputs(rec)
    x_t = np.random.default_rng(0).normal(size=(2 * 3, 50, 12)).astype(np.float32)
    x_t[:, :a] = np.concatenate([oracle["den_x_t"]] * 2)
    t = np.repeat(np.asarray(TS, np.int32), 3)[:, None] * np.ones((1, 50), np.int32)
    out = _forward(model, jax.tree.map(jnp.asarray, inp), jnp.asarray(x_t), jnp.asarray(t))
    out = jax.tree.map(np.asarray, out)
    return name, (a, m), scene_record(name), oracle, out


def _close(a, b, what):
    a, b = np.asarray(a), np.asarray(b)
    assert a.shape == b.shape, f"{what}: shape {a.shape} vs oracle {b.shape}"
    err = float(np.max(np.abs(a - b))) if a.size else 0.0
    assert err <= TOL, f"{what}: max abs error {err:.3g} > {TOL}"


def test_target_builder(case):
    name, _, rec, _, _ = case
    z = np.load(shared_path("data", "parity", f"scene_{name}.npz"))
    tb = features.target_builder(rec)
    _close(tb["agent_origin"], z["derived_agent_agent_origin"], "agent_origin")
    _close(tb["agent_R"], z["derived_agent_agent_R"], "agent_R")
    _close(tb["cps_hist_agent"], z["derived_agent_cps_mean_transform"], "cps_hist_agent")
    _close(tb["cps_fut_agent"], z["derived_agent_cps_mean_fut_transform"], "cps_fut_agent")
    _close(tb["map_ref_pos"], z["derived_map_reference_pos"], "map_ref_pos")
    _close(tb["map_ref_heading"], z["derived_map_reference_heading"], "map_ref_heading")
    # Targets only where observed (the reference leaves garbage at unobserved future steps).
    obs = rec["agent_y_mask"]
    _close(tb["target"][obs], z["derived_agent_target"][obs], "target")


def test_node_and_edge_features(case):
    _, (a, m), rec, o, out = case
    inp = features.model_inputs(rec)
    _close(inp["map_input"], o["enc_feat_x_pl"], "map input")
    _close(inp["hist_input"], o["enc_feat_x_a"], "history input")
    # Edge features computed on device from the padded scene.
    edges = out["edges"]
    sizes = {"pl2a": (a, m), "a2a": (a, a), "pl2pl": (m, m)}
    for g, di, si in GRAPHS:
        ei = o[f"enc_edge_index_{g}"]
        mask = np.asarray(edges[f"{g}_mask"])
        ref = np.zeros_like(mask)
        ref[ei[di], ei[si]] = True
        assert np.array_equal(mask, ref), (
            f"{g}: {int((mask & ~ref).sum())} extra, {int((ref & ~mask).sum())} missing edges"
        )
        assert mask[sizes[g][0] :].sum() == 0 and mask[:, sizes[g][1] :].sum() == 0
        _close(np.asarray(edges[f"{g}_feat"])[ei[di], ei[si]], o[f"enc_feat_{g}"], f"{g} features")


def test_encoder_outputs(case):
    _, (a, m), _, o, out = case
    enc = out["enc"]
    _close(out["x_pl_type_emb"][:m], o["enc_x_pl_type_emb"], "map type embedding")
    _close(out["x_a_time_emb"][:a], o["enc_x_a_time_emb"], "time-window embedding")
    _close(out["x_a_type_emb"][:a], o["enc_x_a_type_emb"], "agent type embedding")
    _close(
        out["x_pl_token_pre_attn"][:m], o["enc_x_pl_token_pre_attn"], "map tokens before attention"
    )
    _close(enc["map_tokens"][:m], o["enc_x_pl"], "map tokens")
    _close(enc["agent_cond"][:a], o["enc_x_a"], "agent condition tokens")
    for g, r in (("pl2a", enc["r_pl2a"]), ("a2a", enc["r_a2a"]), ("pl2pl", out["r_pl2pl"])):
        ei = o[f"enc_edge_index_{g}"]
        _close(r[ei[1], ei[0]], o[f"enc_r_{g}"], f"{g} edge embeddings")


@pytest.mark.parametrize("ti", [0, 1])
def test_denoiser(case, ti):
    _, (a, _), _, o, out = case
    t = TS[ti]
    rows = slice(3 * ti, 3 * ti + 3)
    for k in ("t_embed", "sample_embed", "pl2a_0", "a2a_0", "pl2a_1", "a2a_1"):
        _close(out[k][rows, :a], o[f"den_t{t}_{k}"], f"t={t} {k}")
    _close(out["eps_steps"][rows, :a], o[f"den_eps_t{t}"], f"t={t} eps (layer by layer)")
    _close(out["eps"][rows, :a], o[f"den_eps_t{t}"], f"t={t} eps")
    np.testing.assert_allclose(out["eps_cached"], out["eps"], atol=1e-5, rtol=0)
    assert np.all(np.isfinite(out["eps"]))


def test_model_inputs_jnp_matches_numpy():
    """The jnp path of the features (e.g. under jit) agrees with the host numpy path. (Exact
    float32 parity for coincident map elements is a property of the host path, see
    features.reference_pose.)"""
    rec = scene_record("S2")
    ref = features.model_inputs(rec)
    got = jax.jit(features.model_inputs)(jax.tree.map(jnp.asarray, rec))
    for k, v in ref.items():
        np.testing.assert_allclose(np.asarray(got[k]), v, atol=2e-5, rtol=0, err_msg=k)

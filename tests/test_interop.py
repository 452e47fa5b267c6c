"""Importer of the PyTorch state dict: key set/shapes vs TORCH_KEYS.txt, values, refusals, CLI."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import shared_path
from flax import nnx

from epd_jax import checkpoint, interop
from epd_jax.config import ModelConfig, replace
from epd_jax.model import EPDiffuser

TINY = replace(ModelConfig(), hidden=16, num_heads=2, num_freq_bands=4)


def _torch_keys():
    keys = {}
    for line in shared_path("design", "TORCH_KEYS.txt").read_text().splitlines():
        if not line.strip() or line.startswith("#"):
            continue
        name, rest = line.split(", ", 1)
        dims = rest[rest.index("[") + 1 : rest.index("]")]
        keys[name] = tuple(int(d) for d in dims.split(",") if d.strip())
    return keys


def _abstract(cfg):
    """Model skeleton without random init (the importer overwrites every parameter)."""
    return nnx.eval_shape(lambda: EPDiffuser(cfg, nnx.Rngs(0)))


@pytest.fixture(scope="module")
def full_model():
    return _abstract(ModelConfig())


@pytest.fixture(scope="module")
def tiny_sd():
    rng = np.random.default_rng(1)
    sd = {
        k: rng.normal(size=s).astype(np.float32)
        for k, s in interop.expected_torch_keys(_abstract(TINY)).items()
    }
    for k in sd:  # ALIAS keys of the self-attention layers
        if "attn_prenorm_x_dst" in k and "pl2a_attn_layers" not in k:
            sd[k] = sd[k.replace("x_dst", "x_src")]
    return sd


def test_expected_keys_match_torch_layout(full_model):
    ref = _torch_keys()
    exp = interop.expected_torch_keys(full_model)
    assert len(ref) == 458
    assert exp == ref
    ref_elems = sum(int(np.prod(s)) for s in ref.values())
    assert ref_elems == 3_001_548  # 3,000,780 + 6 alias keys x 128


def test_load_weights_seed0_values(full_model):
    sd = interop.read_state_dict(shared_path("data", "parity", "weights_seed0.npz"))
    interop.load_torch_state_dict(full_model, sd)
    m = full_model
    np.testing.assert_array_equal(
        m.encoder.x_pl_emb.w1[4], sd["encoder.x_pl_emb.mlps.4.0.weight"].T
    )
    np.testing.assert_array_equal(
        m.encoder.x_pl_emb.ln_bias[2], sd["encoder.x_pl_emb.mlps.2.1.bias"]
    )
    np.testing.assert_array_equal(
        m.encoder.type_a_emb.embedding[...], sd["encoder.type_a_emb.weight"]
    )
    np.testing.assert_array_equal(
        m.denoiser.a2a_attn_layers[1].to_g.kernel[...],
        sd["denoiser.a2a_attn_layers.1.to_g.weight"].T,
    )
    np.testing.assert_array_equal(
        m.denoiser.pl2a_attn_layers[0].prenorm_dst.scale[...],
        sd["denoiser.pl2a_attn_layers.0.attn_prenorm_x_dst.weight"],
    )
    np.testing.assert_array_equal(
        m.encoder.pl2pl_layers[0].prenorm_src.bias[...],
        sd["encoder.pl2pl_layers.0.attn_prenorm_x_dst.bias"],
    )
    np.testing.assert_array_equal(
        m.denoiser.output_layer.lin2.kernel[...], sd["denoiser.output_layer.mlp.3.weight"].T
    )
    back = interop.to_torch_state_dict(full_model)
    assert set(back) == set(sd)
    for k in sd:
        np.testing.assert_array_equal(back[k], sd[k], err_msg=k)


def test_roundtrip_tiny(tiny_sd):
    model = _abstract(TINY)
    interop.load_torch_state_dict(model, tiny_sd)
    back = interop.to_torch_state_dict(model)
    for k in tiny_sd:
        np.testing.assert_array_equal(back[k], tiny_sd[k], err_msg=k)


def test_refuses_missing_key(tiny_sd):
    sd = dict(tiny_sd)
    del sd["denoiser.sample_embed.mlps.3.0.bias"]
    with pytest.raises(interop.InteropError, match="missing.*sample_embed.mlps.3.0.bias"):
        interop.load_torch_state_dict(_abstract(TINY), sd)


def test_refuses_unexpected_key(tiny_sd):
    sd = dict(tiny_sd, **{"encoder.bound_type_pl_emb.weight": np.zeros((17, 16), np.float32)})
    with pytest.raises(interop.InteropError, match="unexpected.*bound_type_pl_emb"):
        interop.load_torch_state_dict(_abstract(TINY), sd)


def test_refuses_misshaped_key(tiny_sd):
    sd = dict(tiny_sd)
    k = "encoder.pl2pl_layers.0.to_g.weight"
    sd[k] = sd[k].T  # [in, out] instead of torch's [out, in]
    with pytest.raises(interop.InteropError, match="wrongly shaped.*to_g.weight"):
        interop.load_torch_state_dict(_abstract(TINY), sd)


def test_refuses_inconsistent_alias(tiny_sd):
    sd = dict(tiny_sd)
    k = "denoiser.a2a_attn_layers.0.attn_prenorm_x_dst.weight"
    sd[k] = sd[k] + 1.0
    with pytest.raises(interop.InteropError, match="alias"):
        interop.load_torch_state_dict(_abstract(TINY), sd)


def test_failed_load_leaves_model_unchanged(tiny_sd):
    model = _abstract(TINY)
    interop.load_torch_state_dict(model, tiny_sd)
    before = interop.to_torch_state_dict(model)
    sd = dict(tiny_sd)
    sd.pop(next(iter(sd)))
    sd["encoder.type_pl_emb.weight"] = sd["encoder.type_pl_emb.weight"] + 1.0
    with pytest.raises(interop.InteropError):
        interop.load_torch_state_dict(model, sd)
    after = interop.to_torch_state_dict(model)
    assert all(np.array_equal(before[k], after[k]) for k in before)


def test_read_state_dict_errors(tmp_path):
    with pytest.raises(interop.InteropError, match="no such file"):
        interop.read_state_dict(tmp_path / "nope.npz")
    bad = tmp_path / "w.bin"
    bad.write_bytes(b"x")
    with pytest.raises(interop.InteropError, match="unknown state-dict format"):
        interop.read_state_dict(bad)


def test_cli_writes_restorable_checkpoint(tmp_path, tiny_sd, monkeypatch):
    from experiments import import_torch

    src = tmp_path / "tiny.npz"
    np.savez(src, **tiny_sd)
    out = tmp_path / "ckpt"
    model = import_torch.import_state_dict(src, out, cfg=TINY)
    fresh = _abstract(TINY)
    restored = checkpoint.restore_params(out, nnx.state(fresh, nnx.Param))
    nnx.update(fresh, restored)
    back = interop.to_torch_state_dict(fresh)
    for k in tiny_sd:
        np.testing.assert_array_equal(back[k], tiny_sd[k], err_msg=k)
    assert interop.to_torch_state_dict(model).keys() == tiny_sd.keys()
    # The CLI refuses a bad state dict with exit code 2 and writes nothing.
    bad = dict(tiny_sd)
    bad.pop("denoiser.t_embed.mlp.0.bias")
    np.savez(tmp_path / "bad.npz", **bad)
    assert (
        import_torch.main(
            ["--state-dict", str(tmp_path / "bad.npz"), "--out", str(tmp_path / "ck2")]
        )
        == 2
    )
    assert not (tmp_path / "ck2").exists()

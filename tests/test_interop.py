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


@pytest.mark.parametrize("dtype", [np.int32, np.int64, np.uint8, np.bool_, np.complex64])
def test_refuses_non_floating_dtype(tiny_sd, dtype):
    """An integer (or bool / complex) tensor is refused, naming key and dtype, never cast."""
    sd = dict(tiny_sd)
    k = "encoder.type_a_emb.weight"
    sd[k] = sd[k].astype(dtype)
    with pytest.raises(interop.InteropError, match=rf"non-floating.*{k}: {np.dtype(dtype)}"):
        interop.load_torch_state_dict(_abstract(TINY), sd)


def test_accepts_other_float_widths(tiny_sd):
    import ml_dtypes

    sd = dict(tiny_sd)
    sd["encoder.type_a_emb.weight"] = sd["encoder.type_a_emb.weight"].astype(np.float64)
    sd["denoiser.t_embed.mlp.0.bias"] = sd["denoiser.t_embed.mlp.0.bias"].astype(np.float16)
    sd["denoiser.t_embed.mlp.3.bias"] = sd["denoiser.t_embed.mlp.3.bias"].astype(ml_dtypes.bfloat16)
    model = _abstract(TINY)
    interop.load_torch_state_dict(model, sd)
    back = interop.to_torch_state_dict(model)
    np.testing.assert_array_equal(
        back["encoder.type_a_emb.weight"], tiny_sd["encoder.type_a_emb.weight"]
    )


def test_import_refuses_integer_tensor(tmp_path, tiny_sd):
    from experiments import import_torch

    bad = dict(tiny_sd, **{"encoder.type_a_emb.weight": np.ones((10, 16), np.int32)})
    np.savez(tmp_path / "int.npz", **bad)
    out = tmp_path / "ck"
    with pytest.raises(interop.InteropError, match="encoder.type_a_emb.weight: int32"):
        import_torch.import_state_dict(tmp_path / "int.npz", out, cfg=TINY)
    assert not out.exists()


@pytest.mark.parametrize(
    "content",
    [b"just some text\n", np.random.default_rng(0).bytes(256), b"\x93NUMPY\x01\x00"],
    ids=["text", "random", "npy-magic"],
)
def test_not_an_npz_archive(tmp_path, capsys, content):
    """Not a zip: one line naming the file, never numpy's 'pickled data' message (CLI: exit 2)."""
    from experiments import import_torch

    f = tmp_path / "weights.npz"
    f.write_bytes(content)
    with pytest.raises(interop.InteropError, match="weights.npz: not an .npz archive"):
        interop.read_state_dict(f)
    assert import_torch.main(["--state-dict", str(f), "--out", str(tmp_path / "ck")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(f) in err and "not an .npz archive" in err
    assert "pickle" not in err


def test_npz_with_object_array_is_refused(tmp_path):
    f = tmp_path / "obj.npz"
    np.savez(f, a=np.array([{"x": 1}], dtype=object))
    with pytest.raises(interop.InteropError, match="obj.npz: unreadable .npz archive"):
        interop.read_state_dict(f)
    # A zip that is cut short.
    np.savez(tmp_path / "cut.npz", a=np.zeros(1000, np.float32))
    blob = (tmp_path / "cut.npz").read_bytes()
    (tmp_path / "cut.npz").write_bytes(blob[: len(blob) // 2])
    with pytest.raises(interop.InteropError, match="cut.npz: not an .npz archive"):
        interop.read_state_dict(tmp_path / "cut.npz")

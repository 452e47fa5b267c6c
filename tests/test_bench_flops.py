"""experiments.tools.bench_train_sample.loop_free_flops: FLOP counts that do not undercount
loops."""

import jax
import numpy as np
from _scenes import parity_record
from flax import nnx

from epd_jax import features, layers, train
from epd_jax import model as model_lib
from epd_jax.config import Config, replace
from experiments.tools.bench_train_sample import compiled_flops, encode_prepare_fn, loop_free_flops


def test_loop_free_flops_counts_every_dimension_and_scales_with_samples(monkeypatch):
    cfg = replace(
        Config(),
        **{
            "model.hidden": 16,
            "model.num_heads": 2,
            "model.num_freq_bands": 4,
            "model.num_denoiser_layers": 1,
        },
    )
    gd, params, rest = train.split_model(model_lib.EPDiffuser(cfg.model, nnx.Rngs(0)))
    batch = jax.device_put(
        features.host_inputs(features.stack_fields([parity_record("S2")], frames=False), cfg.model)
    )

    enc_fn = encode_prepare_fn(gd, rest)
    # Force the per-dimension scan everywhere: XLA's count of the plain compile then sees one
    # dimension of every Fourier MLP only.
    monkeypatch.setattr(layers, "_FOURIER_VECTORISE_ROWS", 0)
    as_compiled = compiled_flops(jax.jit(lambda p, b: enc_fn(p, b)).lower(params, batch).compile())
    enc1, step1 = loop_free_flops(gd, params, rest, batch, 1)
    _, step2 = loop_free_flops(gd, params, rest, batch, 2)
    assert layers._FOURIER_VECTORISE_ROWS == 0  # restored
    # 6-, 10- and 5-dimensional embeddings counted once each in the scan: far fewer FLOPs.
    assert enc1 > 2.0 * as_compiled, (enc1, as_compiled)
    # Every op of a cached step is per sample.
    np.testing.assert_allclose(step2 / step1, 2.0, rtol=0.05)

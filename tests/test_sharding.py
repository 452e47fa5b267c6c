"""Data parallelism on 4 simulated CPU devices (subprocess with XLA_FLAGS): the batch is split over
the ``data`` mesh axis and one update gives the same loss and parameters as on one device."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

from conftest import REPO, shared_path

SCRIPT = textwrap.dedent("""
    import os, sys
    sys.path.insert(0, os.path.join(sys.argv[1], "tests"))
    import jax, jax.numpy as jnp, numpy as np
    from flax import nnx
    from _scenes import fields_with_inputs, parity_record
    from epd_jax import train, model as model_lib
    from epd_jax.config import Config, replace
    assert len(jax.devices()) == 4, jax.devices()
    cfg = replace(Config(), **{"model.hidden": 8, "model.num_heads": 2, "model.num_freq_bands": 4,
                               "model.num_denoiser_layers": 1, "train.steps_per_epoch": 1})
    tx = train.make_optimizer(cfg.train, 1)
    fresh = lambda: train.init_state(model_lib.EPDiffuser(cfg.model, nnx.Rngs(0)), tx, cfg)
    gd, _, _ = train.split_model(model_lib.EPDiffuser(cfg.model, nnx.Rngs(0)))
    recs = [parity_record("S2"), parity_record("S1", 7, 20), parity_record("S1", 7, 20),
            parity_record("S2")]
    recs[2]["agent_x"] = recs[2]["agent_x"] * 1.01  # four different scenes
    recs[3]["agent_cps_fut"] = recs[3]["agent_cps_fut"] * 0.99
    host = fields_with_inputs(recs, cfg.model, frames=False)
    step = train.make_train_step(gd, tx, cfg)
    key = jax.random.key(0)
    s1, m1 = step(jax.device_put(fresh(), jax.devices()[0]),
                  jax.device_put(host, jax.devices()[0]), key)
    mesh = train.make_mesh()
    batch = train.shard_batch(host, mesh)
    assert len(batch["x0"].sharding.device_set) == 4
    assert batch["x0"].addressable_shards[0].data.shape[0] == 1  # one scene per device
    s4, m4 = step(train.replicate(fresh(), mesh), batch, key)
    l1, l4 = float(jax.device_get(m1["loss"])), float(jax.device_get(m4["loss"]))
    assert abs(l1 - l4) <= 1e-6 * max(1.0, abs(l1)), (l1, l4)
    for a, b in zip(jax.tree.leaves(s1.params), jax.tree.leaves(s4.params)):
        np.testing.assert_allclose(np.asarray(jax.device_get(a)), np.asarray(jax.device_get(b)),
                                   rtol=1e-5, atol=1e-6)
    try:
        train.shard_batch({"x0": np.zeros((3, 2, 12), np.float32)}, mesh)
        raise SystemExit("expected a divisibility error")
    except ValueError as e:
        assert "not divisible" in str(e)
    print("OK", l1, l4)
""")


def test_data_parallel_matches_single_device():
    shared_path("data", "parity", "scene_S2.npz")  # skip cleanly without the shared data
    env = dict(
        os.environ,
        XLA_FLAGS=(
            os.environ.get("XLA_FLAGS", "")  # conftest's flags too
            + " --xla_force_host_platform_device_count=4"
        ).strip(),
        JAX_PLATFORMS="cpu",
    )
    res = subprocess.run(
        [sys.executable, "-c", SCRIPT, str(REPO)],
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    assert "OK" in res.stdout

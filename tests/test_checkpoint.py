"""Orbax checkpoints: round trip into abstract targets, keep-N, atomicity, params-only files."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx

from epd_jax import checkpoint, train
from epd_jax.config import Config


class _Tiny(nnx.Module):
    def __init__(self, rngs):
        self.lin = nnx.Linear(3, 4, rngs=rngs)
        self.layers = (
            nnx.List([nnx.LayerNorm(4, rngs=rngs) for _ in range(2)])
            if hasattr(nnx, "List")
            else [nnx.LayerNorm(4, rngs=rngs) for _ in range(2)]
        )


def _state(seed=0):
    model = _Tiny(nnx.Rngs(seed))
    tx = optax.adamw(1e-3)
    return train.init_state(model, tx, Config(), base_key=jax.random.key(seed)), tx


def test_roundtrip_into_abstract_target(tmp_path):
    state, tx = _state(0)
    state = state.replace(
        step=jnp.asarray(7, jnp.int32), params=jax.tree.map(lambda x: x + 1.5, state.params)
    )
    with checkpoint.Checkpointer(tmp_path / "ck", keep=2) as ck:
        ck.save(
            7,
            state,
            cursor={"epoch": 1, "shard": 2, "offset": 30, "seed": 4},
            meta={"config": "smoke"},
        )
        abstract = jax.eval_shape(lambda: _state(1)[0])
        restored, cursor, meta = ck.restore(abstract)
    assert cursor == {"epoch": 1, "shard": 2, "offset": 30, "seed": 4}
    assert meta == {"config": "smoke"}
    assert int(restored.step) == 7
    for a, b in zip(jax.tree.leaves(state), jax.tree.leaves(restored)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert jax.tree.structure(restored) == jax.tree.structure(state)


def test_keep_n_and_latest(tmp_path):
    state, _ = _state(0)
    with checkpoint.Checkpointer(tmp_path / "ck", keep=2) as ck:
        for s in (1, 2, 3):
            ck.save(s, state.replace(step=jnp.asarray(s, jnp.int32)))
        ck.wait()
        assert ck.steps() == [2, 3] and ck.latest_step() == 3
        restored, _, _ = ck.restore(state, step=2)
        assert int(restored.step) == 2
        with pytest.raises(checkpoint.CheckpointError, match="step 1"):
            ck.restore(state, step=1)


def test_incomplete_save_is_ignored(tmp_path):
    """A crashed save leaves only a temporary folder, which is never a step (Orbax tmp + rename)."""
    state, _ = _state(0)
    root = tmp_path / "ck"
    with checkpoint.Checkpointer(root, keep=3) as ck:
        ck.save(5, state.replace(step=jnp.asarray(5, jnp.int32)))
    assert sorted(p.name for p in root.iterdir() if not p.name.startswith("."))[0] == "5"
    assert not [p for p in root.iterdir() if "tmp" in p.name]
    # Simulate a crash in the middle of step 6: the temporary folder exists, the rename never ran.
    (root / "6.orbax-checkpoint-tmp-1234" / "state").mkdir(parents=True)
    with checkpoint.Checkpointer(root, keep=3) as ck:
        assert ck.latest_step() == 5
        restored, _, _ = ck.restore(state)
        assert int(restored.step) == 5


def test_restore_rejects_mismatched_target(tmp_path):
    state, _ = _state(0)
    with checkpoint.Checkpointer(tmp_path / "ck") as ck:
        ck.save(1, state)
        bad = jax.tree.map(
            lambda x: (
                jax.ShapeDtypeStruct((x.shape[0] + 1,) + x.shape[1:], x.dtype) if x.ndim else x
            ),
            jax.eval_shape(lambda: state),
        )
        with pytest.raises(Exception):
            ck.restore(bad)
    with pytest.raises(checkpoint.CheckpointError, match="no checkpoint"):
        checkpoint.Checkpointer(tmp_path / "empty").restore(state)


def test_save_restore_params(tmp_path):
    state, _ = _state(3)
    checkpoint.save_params(tmp_path / "w", state.params, meta={"source": "test"})
    abstract = jax.eval_shape(lambda: _state(4)[0].params)
    params = checkpoint.restore_params(tmp_path / "w", abstract)
    for a, b in zip(jax.tree.leaves(state.params), jax.tree.leaves(params)):
        np.testing.assert_array_equal(a, b)
    assert checkpoint.read_params_meta(tmp_path / "w") == {"source": "test"}
    with pytest.raises(checkpoint.CheckpointError, match="not a params checkpoint"):
        checkpoint.restore_params(tmp_path, abstract)

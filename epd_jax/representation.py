"""The representation of histories, futures and map elements, chosen in ONE place.

``of(model_cfg)`` returns the object for ``ModelConfig.representation``; everything that differs
between the two lives on it:

* ``Polynomial`` (EP-Diffuser, reference-notes §1): Bernstein control points; the network diffuses the
  differences of the agent-frame future control points (12 numbers per agent at degree 6);
  trajectories and velocities come from the polynomial and its derivative (6 s horizon).
* ``Sequence`` (Seq-Diffuser, reference-notes §11): per-step displacements; trajectories are their
  cumulative sums and velocities finite differences over 0.1 s steps.

Per representation: the sizes of the network's inputs (``x_dim``, ``hist_input_dim``,
``map_input_dim``), the per-scene model inputs of a record (``inputs``), the decoding of the
diffused variable (``decode``), whether it has control points, where headings come from in
post-processing (``heading_source``) and which node-input embedding the network uses
(``embedding``).
"""

from __future__ import annotations

from typing import Any, Mapping

import jax.numpy as jnp

from epd_jax import features, polynomials

SEQUENCE_DT = 0.1  # s, step of the sequence representation's trajectory grid


class Polynomial:
    """Bernstein control points (the original's representation)."""

    name = "polynomial"
    has_control_points = True
    heading_source = "derivative"  # postprocess: headings from the polynomial's derivative
    embedding = "fourier"  # layers.FourierEmbedding of the flat node inputs

    def __init__(self, model_cfg):
        self.cfg = model_cfg

    @property
    def x_dim(self) -> int:
        """Diffused size per agent: 2 x future degree (12 at degree 6)."""
        return 2 * self.cfg.fut_degree

    @property
    def hist_input_dim(self) -> int:
        return 2 * self.cfg.hist_degree

    @property
    def map_input_dim(self) -> int:
        return 2 * self.cfg.map_degree

    def inputs(self, record: Mapping[str, Any]) -> dict:
        """``features.polynomial_inputs`` of one scene record (numpy or jax)."""
        return features.polynomial_inputs(record)

    def decode(self, x0) -> dict:
        """(..., A, X) sampled x0 (agent frame, metres) -> dict of cps (..., A, P, 2) with c0 = 0,
        traj (..., A, T, 2) and vel (..., A, T, 2) (m/s, 6 s horizon)."""
        c = self.cfg
        cps = polynomials.deltas_to_ctrl(polynomials.unflatten_interleaved(x0))
        pos_b = jnp.asarray(polynomials.future_basis(c.fut_steps, c.fut_degree), x0.dtype)
        vel_b = jnp.asarray(
            polynomials.future_basis(
                c.fut_steps, c.fut_degree, deriv=1, horizon=polynomials.FUT_HORIZON
            ),
            x0.dtype,
        )
        return {
            "cps": cps,
            "traj": polynomials.evaluate(cps, pos_b),
            "vel": polynomials.evaluate(cps, vel_b),
        }


class Sequence:
    """Per-step displacements (Seq-Diffuser, reference-notes §11)."""

    name = "sequence"
    has_control_points = False
    heading_source = "finite_difference"  # postprocess: atan2 of p_k - p_{k-1}
    embedding = "mlp"  # layers.SequenceEmbedding of the flat sequence inputs

    def __init__(self, model_cfg):
        self.cfg = model_cfg

    @property
    def x_dim(self) -> int:
        """Diffused size per agent: 2 x future steps (120 at 60 steps)."""
        return 2 * self.cfg.fut_steps

    @property
    def hist_input_dim(self) -> int:
        return 2 * (self.cfg.hist_steps - 1)

    @property
    def map_input_dim(self) -> int:
        return 2 * (self.cfg.seq_map_points - 1)

    def inputs(self, record: Mapping[str, Any]) -> dict:
        """``features.sequence_inputs`` of one scene record (numpy or jax)."""
        return features.sequence_inputs(record, self.cfg.seq_map_points, self.cfg.fut_steps)

    def decode(self, x0) -> dict:
        """(..., A, X) sampled per-step displacements -> traj (cumulative sums, p_0 = 0) and vel
        (finite differences over 0.1 s); no control points (``cps`` None)."""
        traj = jnp.cumsum(polynomials.unflatten_interleaved(x0), axis=-2)  # (..., A, T, 2)
        prev = jnp.concatenate([jnp.zeros_like(traj[..., :1, :]), traj[..., :-1, :]], axis=-2)
        return {"cps": None, "traj": traj, "vel": (traj - prev) / SEQUENCE_DT}


REPRESENTATIONS = {"polynomial": Polynomial, "sequence": Sequence}


def of(model_cfg) -> Polynomial | Sequence:
    """The representation object of a ``ModelConfig`` (or anything with its fields)."""
    name = model_cfg.representation
    if name not in REPRESENTATIONS:
        raise ValueError(
            f"unknown representation {name!r} (ModelConfig.representation): expected "
            f"one of {sorted(REPRESENTATIONS)}"
        )
    return REPRESENTATIONS[name](model_cfg)

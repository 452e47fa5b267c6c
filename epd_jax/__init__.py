"""epd-jax: EP-Diffuser (Yao et al., RA-L 2025) in JAX / Flax NNX.

Importing the package loads only the light, dependency-free core (so data-prep workers start fast);
the rest is imported by module:

  * ``epd_jax.polynomials`` / ``geometry``: Bernstein and SE(2) math (numpy or jnp, any prefix).
  * ``epd_jax.schema`` / ``config``: the scene record written by ``data_prep``; frozen configs.
  * ``epd_jax.data``: shard loader (manifest check, shuffling, batches, resumable cursor).
  * ``epd_jax.model`` (+ ``features``, ``layers``, ``encoder``, ``denoiser``): the network.
  * ``epd_jax.diffusion`` / ``train`` / ``sampler`` / ``checkpoint``: schedule and DDIM, the jitted
    train step, the single jitted sampler (``sampler.make_sample_fn``), Orbax checkpoints.
  * ``epd_jax.postprocess`` / ``baselines`` / ``metrics`` (``metrics.scene``) / ``subsets`` /
    ``plots``: evaluation.
  * ``epd_jax.interop``: import of the original PyTorch weights.
"""

from epd_jax import config, geometry, polynomials, schema

__all__ = ["config", "geometry", "polynomials", "schema"]
__version__ = "0.1.0"

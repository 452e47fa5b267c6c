"""epd-jax: EP-Diffuser (Yao et al., RA-L 2025) in JAX / Flax NNX.

Public surface (internals may move):
  * ``epd_jax.polynomials`` / ``epd_jax.geometry``: Bernstein and SE(2) math (numpy or jnp).
  * ``epd_jax.schema``: the scene-record format written by ``data_prep`` and read everywhere.
  * ``epd_jax.config``: frozen configuration dataclasses.
"""

from epd_jax import config, geometry, polynomials, schema

__all__ = ["config", "geometry", "polynomials", "schema"]
__version__ = "0.1.0"

"""Array-namespace dispatch: the same math serves data prep (numpy float64) and the model (jnp).

A function written against ``xp = array_namespace(*args)`` runs in numpy when every argument is a
numpy array or Python scalar, and in ``jax.numpy`` as soon as one argument is a JAX array (a tracer
under ``jit`` is one too). Data prep therefore never touches JAX devices, and the model never sees
float64 numpy constants promoted behind its back.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def array_namespace(*arrays):
    """Returns ``jax.numpy`` if any argument is a JAX array, else ``numpy``."""
    for a in arrays:
        if isinstance(a, jax.Array):
            return jnp
    return np


def matmul_kwargs(xp) -> dict:
    """Pins full float32 precision for jnp matmuls/einsums (accelerators default to TF32-like
    passes, which on ~100 m coordinates become centimetre errors); numpy takes no such argument."""
    return {"precision": jax.lax.Precision.HIGHEST} if xp is jnp else {}

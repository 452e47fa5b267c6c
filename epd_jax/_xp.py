"""Array-namespace dispatch: the same math serves data prep (numpy float64) and the model (jnp).

A function written against ``xp = array_namespace(*args)`` runs in numpy when every argument is a
numpy array or Python scalar, and in ``jax.numpy`` as soon as one argument is a JAX array (a tracer
under ``jit`` is one too). Data prep therefore never touches JAX devices, and the model never sees
float64 numpy constants promoted behind its back.

JAX is looked up, not imported: no argument can be a JAX array before JAX is imported, so the
numpy-only users (data-prep workers, argument parsing of every command) never pay JAX's import.
"""

from __future__ import annotations

import sys

import numpy as np


def array_namespace(*arrays):
    """Returns ``jax.numpy`` if any argument is a JAX array, else ``numpy``."""
    jax = sys.modules.get("jax")
    if jax is None:
        return np
    for a in arrays:
        if isinstance(a, jax.Array):
            return jax.numpy
    return np


def matmul_kwargs(xp) -> dict:
    """Pins full float32 precision for jnp matmuls/einsums (accelerators default to TF32-like
    passes, which on ~100 m coordinates become centimetre errors); numpy takes no such argument."""
    if xp is np:
        return {}
    import jax

    return {"precision": jax.lax.Precision.HIGHEST}

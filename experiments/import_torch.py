"""Imports the original EP-Diffuser PyTorch weights into an epd-jax params checkpoint.

    python -m experiments.import_torch --state-dict FILE --out CKPT_DIR [--trust-pickle]

FILE: an ``.npz`` with the reference's state-dict keys (TORCH_KEYS.txt) or a PyTorch / Lightning
checkpoint (``.ckpt``/``.pt``; needs torch). The model is the released configuration
(``ModelConfig()``); the output is an ``epd_jax.checkpoint.save_params`` checkpoint of the
``nnx.Param`` state (restore with ``checkpoint.restore_params(CKPT_DIR, nnx.state(model, nnx.Param))``).
"""

from __future__ import annotations

import argparse
import pathlib
import sys

from flax import nnx

from epd_jax import checkpoint, interop
from epd_jax.config import Config, ModelConfig
from epd_jax.model import EPDiffuser, count_params


def import_state_dict(
    state_dict_path: str | pathlib.Path,
    out: str | pathlib.Path,
    cfg: ModelConfig = ModelConfig(),
    trust_pickle: bool = False,
) -> EPDiffuser:
    """Reads, validates and loads the state dict, writes the params checkpoint; returns the model."""
    out = pathlib.Path(out)
    if out.exists():
        raise FileExistsError(f"{out}: output checkpoint already exists (refusing to overwrite)")
    sd = interop.read_state_dict(state_dict_path, trust_pickle=trust_pickle)
    # Abstract construction (no random init): every parameter is overwritten by the import.
    model = nnx.eval_shape(lambda: EPDiffuser(cfg, nnx.Rngs(0)))
    interop.load_torch_state_dict(model, sd, where=str(state_dict_path))
    # The original's run: its model with every other setting at the original's defaults.
    checkpoint.export_model(
        out,
        nnx.state(model, nnx.Param),
        Config(name="original", model=cfg),
        meta={
            "source": str(pathlib.Path(state_dict_path).absolute()),
            "format": "torch_state_dict",
            "num_params": count_params(model),
        },
    )
    return model


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--state-dict", required=True, help=".npz / .ckpt / .pt of the PyTorch model")
    ap.add_argument("--out", required=True, help="checkpoint directory to create")
    ap.add_argument(
        "--trust-pickle",
        action="store_true",
        help="allow arbitrary pickled objects in a .ckpt (trusted files only)",
    )
    args = ap.parse_args(argv)
    try:
        model = import_state_dict(args.state_dict, args.out, trust_pickle=args.trust_pickle)
    except (interop.InteropError, FileExistsError) as err:
        print(f"import_torch: {err}", file=sys.stderr)
        return 2
    print(f"imported {count_params(model):,} parameters from {args.state_dict} -> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

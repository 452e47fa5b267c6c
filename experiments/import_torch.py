"""Imports the original EP-Diffuser PyTorch weights into an epd-jax params checkpoint.

    python -m experiments.import_torch --state-dict FILE --out CKPT_DIR [--trust-pickle]

FILE: an ``.npz`` with the reference's state-dict keys (TORCH_KEYS.txt) or a PyTorch / Lightning
checkpoint (``.ckpt``/``.pt``; needs torch). The model is the released configuration
(``ModelConfig()``); the output is an ``epd_jax.checkpoint.save_params`` checkpoint of the
``nnx.Param`` state (restore with ``checkpoint.restore_params(CKPT_DIR, nnx.state(model, nnx.Param))``).

A bad input (missing, unexpected or misshaped keys, a tensor of a non-floating dtype such as int32
or bool, non-finite values, a file that is not an .npz archive, an existing CKPT_DIR) gives one
line on stderr naming the file and the problem, and exit code 2; nothing is written.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
from typing import TYPE_CHECKING

from epd_jax import cli
from epd_jax.config import Config, ModelConfig

if TYPE_CHECKING:
    from epd_jax.model import EPDiffuser


def import_state_dict(
    state_dict_path: str | pathlib.Path,
    out: str | pathlib.Path,
    cfg: ModelConfig = ModelConfig(),
    trust_pickle: bool = False,
) -> EPDiffuser:
    """Reads, validates and loads the state dict, writes the params checkpoint; returns the model."""
    from flax import nnx

    from epd_jax import checkpoint, interop
    from epd_jax.model import EPDiffuser, count_params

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


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m experiments.import_torch", description=__doc__.split("\n\n")[0]
    )
    ap.add_argument("--state-dict", required=True, help=".npz / .ckpt / .pt of the PyTorch model")
    ap.add_argument("--out", required=True, help="checkpoint directory to create")
    ap.add_argument(
        "--trust-pickle",
        action="store_true",
        help="allow arbitrary pickled objects in a .ckpt (trusted files only)",
    )
    return cli.add_common_args(ap)


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    cli.setup(args)
    from epd_jax import interop
    from epd_jax.model import count_params

    try:
        model = import_state_dict(args.state_dict, args.out, trust_pickle=args.trust_pickle)
    except (interop.InteropError, FileExistsError) as err:
        return cli.fail("import_torch", err, args)
    print(f"imported {count_params(model):,} parameters from {args.state_dict} -> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""What every command shares around its one library call: common flags, setup, one error style.

A command is: parse arguments -> ``setup(args)`` -> build a ``Config`` -> call one library
function -> write results. This module imports nothing heavy, so a usage error or ``--help``
never waits for JAX (``setup`` imports it, after parsing).

Error style: a known bad input (a missing or corrupt file, a manifest that does not match the
model, an unknown config field, an unwritable output folder, a non-finite loss) is ONE line on
stderr, ``<command>: <message naming the file and the problem>``, and exit code 2. ``--debug``
prints the traceback above that line and keeps every XLA / Orbax log line. Anything else is a
bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import sys
import traceback

from epd_jax import runtime


def add_common_args(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """``--debug`` and ``--no-compile-cache`` (see ``epd_jax.runtime``)."""
    g = parser.add_argument_group("process")
    g.add_argument(
        "--debug",
        action="store_true",
        help="tracebacks for known errors too, and the full XLA/Orbax log",
    )
    g.add_argument(
        "--no-compile-cache",
        action="store_true",
        help=f"no persistent compilation cache (default folder {runtime.default_cache_dir()}, "
        f"set by ${runtime.CACHE_DIR_ENV}; ${runtime.CACHE_SWITCH_ENV}=0 also turns it off)",
    )
    return parser


def setup(args: argparse.Namespace) -> None:
    """Compilation cache and log filter from the common flags; call right after parsing."""
    runtime.configure(
        compile_cache=not getattr(args, "no_compile_cache", False),
        quiet=not getattr(args, "debug", False),
    )


def known_errors(*extra: type[BaseException]) -> tuple[type[BaseException], ...]:
    """The bad-input errors every model/shard/output command can meet, plus ``extra``."""
    from epd_jax import evaluate, loop

    return (*evaluate.input_errors(), loop.TrainError, *extra)


def fail(prog: str, error: BaseException, args: argparse.Namespace | None = None) -> int:
    """Prints the one-line message (with the traceback first under ``--debug``); returns 2."""
    if args is not None and getattr(args, "debug", False):
        traceback.print_exception(error)
    print(f"{prog}: {error}", file=sys.stderr)
    return 2

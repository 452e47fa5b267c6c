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

    return (*evaluate.input_errors(), loop.TrainError, GuidanceArgError, *extra)


def fail(prog: str, error: BaseException, args: argparse.Namespace | None = None) -> int:
    """Prints the one-line message (with the traceback first under ``--debug``); returns 2."""
    if args is not None and getattr(args, "debug", False):
        traceback.print_exception(error)
    print(f"{prog}: {error}", file=sys.stderr)
    return 2


# ----------------------------------------------------------------------------------------------
# Guidance options (sample, eval, sweep): parsed here, turned into a GuidanceSpec by ``guidance``
# ----------------------------------------------------------------------------------------------


def add_guidance_args(parser: argparse.ArgumentParser, sweep: bool = False):
    """The controllable-generation flags (``epd_jax.guidance``) of ``sample``, ``eval`` and
    ``sweep``; ``guidance_from_args`` builds the spec."""
    g = parser.add_argument_group("guidance (epd_jax.guidance)")
    g.add_argument(
        "--guide",
        default=None,
        help="costs and weights, e.g. collision=1.0,offroad=1.0 (costs: collision, offroad, "
        "goal, speed, comfort, lane)"
        + (
            "; with --guide-weights: names (factor 1) or NAME=FACTOR, each row's weight times "
            "the factor (collision=1,offroad=10)"
            if sweep
            else ""
        ),
    )
    if sweep:
        g.add_argument(
            "--guide-weights",
            default=None,
            help="comma list of weights given to every --guide cost, one row each (e.g. "
            "0,0.1,1,10); one compiled sampler for all",
        )
    g.add_argument("--guide-mode", default="x0", choices=("x0", "full"))
    g.add_argument("--guide-last-steps", type=int, default=None, help="guide the last k steps only")
    g.add_argument("--guide-inner-steps", type=int, default=1, help="corrections per step")
    g.add_argument(
        "--guide-max-step",
        type=float,
        default=1.0,
        help="clip of one correction per sample and agent (m); 0: no clip",
    )
    g.add_argument(
        "--guide-param",
        action="append",
        default=[],
        metavar="COST.KEY=VALUE",
        help="static cost parameter, e.g. speed.limit=15 or offroad.margin=0.5 (repeatable)",
    )
    g.add_argument(
        "--goal",
        action="append",
        default=[],
        metavar="AGENT:X,Y[,T]",
        help="goal of an agent (id, 'focal' or 'av') at global X,Y (m) at T s (default 6) "
        "(repeatable; weight from --guide goal=W, default 0.1: the squared-distance cost moves "
        "the end point by 6 W times its error per correction)",
    )
    g.add_argument(
        "--fix-agents",
        default=None,
        help="comma list of agent ids ('focal', 'av' too) held on a given future",
    )
    g.add_argument(
        "--fix-from",
        default="log",
        help="'log' (the logged future) or an .npz of scenario_id, agent_id, traj (N, 60, 2) "
        "global positions",
    )
    return parser


DEFAULT_GOAL_WEIGHT = 0.1  # see epd_jax.guidance.goal_cost: converges for weights below 1/3


class GuidanceArgError(ValueError):
    """A malformed guidance flag (named)."""


def _number(text: str, flag: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise GuidanceArgError(f"{flag}: {text!r} is not a number") from None


def _value(text: str):
    """A --guide-param value: int, float, bool, None or the string."""
    low = text.strip().lower()
    if low in ("true", "false"):
        return low == "true"
    if low in ("none", "null"):
        return None
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return text


def parse_guide(text: str | None, names_only: bool = False) -> dict[str, float | None]:
    """``collision=1.0,offroad=2`` -> {name: weight}; ``names_only`` (a weight sweep): a name may
    come without a weight, ``collision,offroad=10`` -> {collision: None, offroad: 10.0} (the
    sweep's factors: None is 1)."""
    out: dict[str, float | None] = {}
    for part in (text or "").split(","):
        part = part.strip()
        if not part:
            continue
        name, eq, w = part.partition("=")
        if not eq and not names_only:
            raise GuidanceArgError(f"--guide: {part!r} needs a weight (NAME=WEIGHT)")
        out[name.strip()] = _number(w, "--guide") if eq else None
    return out


def parse_goal(text: str):
    """``AGENT:X,Y[,T]`` -> (agent, (x, y), t or None)."""
    agent, colon, rest = text.rpartition(":")
    nums = [p for p in rest.split(",") if p.strip()]
    if not colon or not agent or len(nums) not in (2, 3):
        raise GuidanceArgError(f"--goal: {text!r} is not AGENT:X,Y[,T]")
    vals = [_number(v, "--goal") for v in nums]
    return agent, (vals[0], vals[1]), (vals[2] if len(vals) == 3 else None)


def parse_guide_params(items) -> dict[str, dict]:
    """``--guide-param`` values ``COST.KEY=VALUE`` -> {cost: {key: value}}."""
    params: dict[str, dict] = {}
    for item in items or ():
        key, eq, val = item.partition("=")
        cost, dot, name = key.partition(".")
        if not eq or not dot:
            raise GuidanceArgError(f"--guide-param: {item!r} is not COST.KEY=VALUE")
        params.setdefault(cost.strip(), {})[name.strip()] = _value(val.strip())
    return params


def guidance_from_args(args: argparse.Namespace):
    """The ``guidance.GuidanceSpec`` of the parsed flags, or None when no guidance flag is set.

    Raises:
      GuidanceArgError (a ValueError) naming the flag.
    """
    from epd_jax import guidance

    names_only = getattr(args, "guide_weights", None) is not None
    weights = parse_guide(args.guide, names_only=names_only)
    goals = [parse_goal(t) for t in args.goal]
    fix = tuple(a.strip() for a in (args.fix_agents or "").split(",") if a.strip())
    file_fix = args.fix_from != "log"
    if not weights and not goals and not fix and not file_fix:
        return None
    if goals and "goal" not in weights:
        weights["goal"] = None if names_only else DEFAULT_GOAL_WEIGHT
    if "goal" in weights and not goals:
        raise GuidanceArgError("--guide goal=...: no --goal given")
    params = parse_guide_params(args.guide_param)
    fix_from = "log" if not file_fix else guidance.load_fixed_futures(args.fix_from)
    try:
        cfg = guidance.GuidanceConfig(
            costs=tuple(weights),
            mode=args.guide_mode,
            last_steps=args.guide_last_steps,
            inner_steps=args.guide_inner_steps,
            max_step=None if args.guide_max_step == 0 else args.guide_max_step,
            cost_params=params,
            fix_agents=bool(fix) or file_fix,
            max_goals=max(1, len(goals)),
        )
        return guidance.GuidanceSpec(
            cfg,
            # a sweep's --guide values are factors of each row's weight (a bare name: 1)
            weights={k: float(1.0 if v is None else v) for k, v in weights.items()},
            goals=tuple(guidance.Goal(a, xy, t) for a, xy, t in goals),
            fix=fix,
            fix_from=fix_from,
        )
    except ValueError as e:
        raise GuidanceArgError(f"guidance: {e}") from e

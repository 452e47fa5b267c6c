"""SUMO traffic simulations -> Argoverse 2 scenario folders (extra ``[sumo]``: eclipse-sumo, sumolib).

``python -m data_prep sumo --out DIR --scenes N [--network grid|spider|random|<city>|FILE.net.xml]
[--seed S] [--workers N]`` writes ``DIR/<scenario_id>/scenario_<id>.parquet`` and
``log_map_archive_<id>.json`` in the exact A2 schema (shared/data/real/README.md), readable by
``data_prep.readers.argoverse2.read_scenario_folder``. Modules: ``network`` (nets), ``simulate`` (demand,
SUMO run, FCD), ``scenes`` (AV, perception, focal, noise, parquet), ``map_export`` (map JSON),
``generate`` (jobs, workers, determinism).

City networks (``braunschweig``, ``berlin``) are OpenStreetMap-derived networks shipped with the
eclipse-sumo wheel: (c) OpenStreetMap contributors, ODbL 1.0.
"""

from __future__ import annotations

import argparse
import pathlib


def add_cli(subparsers) -> None:
    """Register ``python -m data_prep sumo``."""
    p = subparsers.add_parser(
        "sumo",
        help="generate A2-format scenarios from SUMO traffic simulations",
        description=__doc__.split("\n\n")[1] if "\n\n" in __doc__ else None,
    )
    p.add_argument("--out", required=True, type=pathlib.Path, help="output folder")
    p.add_argument("--scenes", required=True, type=int, help="number of scenarios")
    p.add_argument(
        "--network",
        default="grid",
        help="grid | spider | random | braunschweig | berlin | FILE.net.xml",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=1, help="parallel simulations")
    p.add_argument(
        "--windows-per-run",
        type=int,
        default=4,
        help="110-step scenes cut from one simulation (different AVs)",
    )
    p.add_argument("--warmup", type=float, default=60.0, help="seconds simulated before scenes")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_run_cli)


def _run_cli(args: argparse.Namespace) -> int:
    import sys

    from data_prep.sumo.generate import JobSettings, generate
    from data_prep.sumo.network import SumoError

    if args.scenes < 1:
        print("error: --scenes must be >= 1", file=sys.stderr)
        return 2
    settings = JobSettings(
        network=args.network, warmup_s=args.warmup, windows_per_run=args.windows_per_run
    )
    try:
        res = generate(
            args.out, args.scenes, args.seed, args.workers, settings, progress=not args.no_progress
        )
    except (SumoError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(
        f"sumo: {len(res['scenarios'])} scenes -> {args.out} in {res['seconds']:.1f} s "
        f"({res['scenes_per_cpu_minute']:.1f} scenes per CPU-minute)"
    )
    return 0

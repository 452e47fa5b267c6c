"""``python -m data_prep <subcommand>``: offline data preparation.

Subcommands come from modules that expose ``add_cli(subparsers)`` (registering a parser whose
``func(args) -> int`` runs it). A module is listed if it exists and imported only when its
subcommand runs, so ``--help`` stays fast and the list grows as readers land:
  av2     Argoverse 2 scenario folders -> shards (this file)
  priors  ``data_prep.priors_estimate``;  waymo  ``data_prep.waymo``;  sumo  ``data_prep.sumo``
  av2-sensor  ``data_prep.readers.av2_sensor`` (AV2 sensor logs -> A2 scenario folders)
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import pathlib
import sys

_PLUGINS = {
    "priors": "data_prep.priors_cli",
    "waymo": "data_prep.waymo",
    "sumo": "data_prep.sumo",
    "av2-sensor": "data_prep.readers.av2_sensor",
}
_DEFAULT_PREPARE = "data_prep.scene:prepare_scenario"
# The av2 caps of val / test shards. Training shards must have the model's Config.data caps
# (epd_jax.schema.SceneSizes' defaults, 64 / 160); val / test shards are sampled, scored and read
# by the validation monitor, all of which take any caps and cut each batch to its size bucket, so
# they default to caps that drop nothing on the real A2, sensor-log and WOMD scenes here (largest:
# 189 agents, 237 map elements) and to zstd, which keeps the padding off the disk.
_SCORED_SPLIT_CAPS = (256, 512)
_SHARED_PRIORS = pathlib.Path(__file__).resolve().parents[2] / "shared" / "data" / "priors"


def add_degree_args(p: argparse.ArgumentParser) -> None:
    """``--hist-degree``, ``--fut-degree``, ``--map-degree`` (shared by the av2 and waymo parsers):
    polynomial degrees of the tracker, the future fit and the map fit. They go into ``SceneSizes``
    (hence the manifest's ``sizes`` and ``degrees``) and choose the prior entries read."""
    g = p.add_argument_group("polynomial degrees (ablations; the model config must match them)")
    g.add_argument(
        "--hist-degree",
        type=_degree,
        default=5,
        metavar="D",
        help="history tracker degree; reads entry D of the 5 s priors (default: 5)",
    )
    g.add_argument(
        "--fut-degree",
        type=_degree,
        default=6,
        metavar="D",
        help="future fit degree; reads entry D of the 6 s priors (default: 6)",
    )
    g.add_argument(
        "--map-degree", type=_degree, default=3, metavar="D", help="map element degree (default: 3)"
    )


def _degree(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer degree, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"a degree must be >= 1, got {value}")
    return value


def degree_kwargs(args: argparse.Namespace) -> dict[str, int]:
    """The ``SceneSizes`` degree fields given on the command line."""
    return {
        "hist_degree": args.hist_degree,
        "fut_degree": args.fut_degree,
        "map_degree": args.map_degree,
    }


def add_av2_cli(subparsers) -> None:
    p = subparsers.add_parser(
        "av2",
        help="Argoverse 2 motion-forecasting scenarios -> shards",
        description="Prepare Argoverse 2 scenario folders (<id>/scenario_<id>.parquet + map JSON) "
        "into Arrow shards with a manifest. Reruns resume: complete shards are kept.",
    )
    p.add_argument(
        "--raw",
        required=True,
        type=pathlib.Path,
        help="folder of scenario folders (or of <split>/ or <split>/raw/ folders)",
    )
    p.add_argument("--out", required=True, type=pathlib.Path, help="output shard folder")
    p.add_argument(
        "--priors",
        type=pathlib.Path,
        default=None,
        help="priors root holding argoverse2/<family>/<family>_<k>s.json",
    )
    p.add_argument(
        "--split",
        choices=("train", "val", "test"),
        default="train",
        help="test: no future (no future fit)",
    )
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        help="worker processes (default: all CPUs; 1 = in this process)",
    )
    p.add_argument("--limit", type=int, default=None, help="first N scenarios (sorted by id)")
    p.add_argument(
        "--max-agents",
        type=int,
        default=None,
        help="agent cap (default by split: train the model's Config.data caps, 64 agents / 160 "
        "map elements, which training requires; val / test 256 / 512, since sampling, scoring "
        "and the validation monitor take any caps)",
    )
    p.add_argument(
        "--max-map-elements", type=int, default=None, help="map element cap (default by split)"
    )
    p.add_argument("--shard-size", type=int, default=1000, help="scenarios per shard")
    p.add_argument("--strict", action="store_true", help="stop at the first failing scenario")
    p.add_argument(
        "--compression",
        choices=("none", "zstd", "lz4"),
        default=None,
        help="Arrow IPC buffer compression (default: none for train, memory-mapped zero-copy "
        "reads; zstd for val / test, whose generous caps are mostly padding)",
    )
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="delete shards of another run in --out instead of refusing",
    )
    p.add_argument("--executor", choices=("local", "ray"), default="local")
    p.add_argument("--address", default=None, help="Ray cluster address (--executor ray)")
    p.add_argument(
        "--prepare",
        default=_DEFAULT_PREPARE,
        help="module:function making (record, stats) from a folder (default: %(default)s)",
    )
    p.add_argument("--no-progress", action="store_true")
    add_degree_args(p)
    p.set_defaults(func=run_av2)


def find_scenario_folders(raw: pathlib.Path, split: str) -> list[pathlib.Path]:
    """Scenario folders of ``raw`` (layouts ``raw/<id>/``, ``raw/<split>/<id>/``,
    ``raw/<split>/raw/<id>/``), sorted by id. Every non-hidden subfolder counts: one without its
    files is reported as a skipped scenario, not silently ignored."""
    if not raw.is_dir():
        raise FileNotFoundError(f"--raw {raw}: not a directory")
    root = raw
    for cand in (raw / split / "raw", raw / split):
        if cand.is_dir():
            root = cand
            break
    folders = sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith("."))
    if not folders:
        raise FileNotFoundError(f"--raw {raw}: no scenario folders in {root}")
    return folders


def _no_priors_message() -> str:
    shared = (
        f"the published EP-Diffuser priors are in {_SHARED_PRIORS}"
        if _SHARED_PRIORS.is_dir()
        else "the published EP-Diffuser priors ship as <priors>/argoverse2/<family>/"
        "<family>_<k>s.json (see reference-notes §2.3)"
    )
    return (
        "error: --priors DIR is required (trajectory priors for tracking and the future fit). "
        f"Either point it at existing priors ({shared}), or estimate them from your data: "
        "python -m data_prep priors --raw RAW --out PRIORS/argoverse2"
    )


def run_av2(args: argparse.Namespace) -> int:
    if args.priors is None:
        print(_no_priors_message(), file=sys.stderr)
        return 2
    from data_prep import executor as executor_mod
    from data_prep import shards
    from data_prep.priors import PriorsError, load_priors
    from epd_jax.schema import SceneSizes

    try:
        folders = find_scenario_folders(args.raw, args.split)
        priors = load_priors(
            args.priors, "argoverse2", hist_degree=args.hist_degree, fut_degree=args.fut_degree
        )
    except (FileNotFoundError, PriorsError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.limit is not None:
        folders = folders[: args.limit]
    train = args.split == "train"
    cap_a, cap_m = (
        (SceneSizes().max_agents, SceneSizes().max_map_elements) if train else _SCORED_SPLIT_CAPS
    )
    sizes = SceneSizes(
        max_agents=cap_a if args.max_agents is None else args.max_agents,
        max_map_elements=cap_m if args.max_map_elements is None else args.max_map_elements,
        hist_steps=50,
        fut_steps=60,
        **degree_kwargs(args),
    )
    compression = args.compression or ("none" if train else "zstd")
    compression = None if compression == "none" else compression
    ex = executor_mod.make_executor(args.executor, args.workers, args.address)
    bar = None
    if not args.no_progress:
        from tqdm import tqdm

        bar = tqdm(total=len(folders), unit="scene", desc=f"av2 {args.split}", file=sys.stderr)
    skipped = [0]

    def progress(item) -> None:
        meta = item.meta if isinstance(item, shards.ShardResult) else item
        skipped[0] += len(meta["skipped"])
        if bar is not None:
            bar.update(len(meta["inputs"]))
            bar.set_postfix(skipped=skipped[0])

    source = {"raw": str(args.raw.resolve()), "limit": args.limit}
    try:
        summary = shards.build_dataset(
            [str(f) for f in folders],
            args.out,
            sizes=sizes,
            dataset="argoverse2",
            split=args.split,
            priors=priors,
            priors_identity=priors.identity(),
            prepare=args.prepare,
            executor=ex,
            shard_size=args.shard_size,
            strict=args.strict,
            compression=compression,
            overwrite=args.overwrite,
            source=source,
            progress=progress,
        )
    except (shards.PrepError, executor_mod.ExecutorError) as e:
        if bar is not None:
            bar.close()
        print(f"error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        if bar is not None:
            bar.close()
        print(
            "interrupted: complete shards are kept; rerun the same command to resume",
            file=sys.stderr,
        )
        return 130
    if bar is not None:
        bar.close()
    m = summary.manifest
    print(
        f"av2 {args.split}: {m['num_scenes']} scenes in {m['num_shards']} shards -> {args.out} "
        f"({len(summary.resumed)} shards kept from an earlier run, {m['num_skipped']} scenarios "
        f"skipped)"
    )
    for s in m["skipped"][:10]:
        print(f"  skipped {s['scenario_id']}: {s['reason']}")
    if m["num_skipped"] > 10:
        print(f"  ... and {m['num_skipped'] - 10} more (manifest.json 'skipped')")
    note = truncation_note(m, sizes)
    if note:
        print(note, file=sys.stderr)
    if m["num_scenes"] == 0:
        print("error: no scenario could be prepared", file=sys.stderr)
        return 1
    return 0


def truncation_note(manifest: dict, sizes) -> str | None:
    """One line when the caps dropped agents or map elements (the manifest's ``truncation``)."""
    t = manifest.get("truncation", {})
    if not (t.get("agents_dropped") or t.get("map_elements_dropped")):
        return None
    return (
        f"note: the caps ({sizes.max_agents} agents, {sizes.max_map_elements} map elements) "
        f"dropped {t.get('agents_dropped', 0)} agents from {t.get('scenes_truncated_agents', 0)} "
        f"scenes and {t.get('map_elements_dropped', 0)} map elements from "
        f"{t.get('scenes_truncated_map', 0)} scenes (nearest kept; manifest.json 'truncation'); "
        "raise --max-agents / --max-map-elements to keep them"
    )


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The CLI parser; only the plugin module of ``command`` (if any) is imported."""
    parser = argparse.ArgumentParser(prog="python -m data_prep", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="<subcommand>")
    add_av2_cli(sub)
    for name, module in _PLUGINS.items():
        if importlib.util.find_spec(module) is None:
            continue
        if name == command:
            importlib.import_module(module).add_cli(sub)
        else:  # listed without importing it (heavy imports would slow every --help)
            sub.add_parser(name, help=f"see `python -m data_prep {name} --help` ({module})")
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    command = next((a for a in argv if not a.startswith("-")), None)
    args = build_parser(command).parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())

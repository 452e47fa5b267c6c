"""SUMO road networks for scene generation: generated (netgenerate) or shipped city networks.

``--network`` accepts
  * ``grid`` / ``spider`` / ``random``: built with ``netgenerate`` (several lanes, sidewalks,
    pedestrian crossings, bike lanes and traffic lights guessed; well under a second);
  * a city name from ``CITIES``: OSM-derived networks shipped inside the ``eclipse-sumo`` wheel under
    ``sumo/tools/`` (map data (c) OpenStreetMap contributors, ODbL 1.0: credit OpenStreetMap when
    publishing anything made from them);
  * a path to a ``*.net.xml`` / ``*.net.xml.gz`` file.
"""

from __future__ import annotations

import os
import pathlib
import shutil
import subprocess

GENERATED = ("grid", "spider", "random")
# name -> path relative to the sumo package's tools/ folder (lon/lat range in the file's header).
CITIES = {
    "braunschweig": "game/bs3d/bs.net.xml",  # 10.526-10.549 E, 52.270-52.289 N
    "berlin": "game/DRT/osm.net.xml",  # 13.454-13.576 E, 52.424-52.460 N (Neukoelln / Treptow)
}


class SumoError(RuntimeError):
    """SUMO is missing or one of its tools failed; the message says which and why."""


def sumo_home() -> pathlib.Path:
    """The SUMO installation of the ``eclipse-sumo`` wheel (extra ``[sumo]``)."""
    try:
        import sumo  # the eclipse-sumo wheel
    except ImportError as e:
        raise SumoError(
            "SUMO is not installed: pip install 'epd-jax[sumo]' (eclipse-sumo, sumolib)"
        ) from e
    return pathlib.Path(sumo.SUMO_HOME)


def sumo_env() -> dict:
    """Environment for SUMO subprocesses (SUMO_HOME set: enables XML schema lookup locally)."""
    env = dict(os.environ)
    env["SUMO_HOME"] = str(sumo_home())
    return env


def binary(name: str) -> str:
    """Path of a SUMO executable (``sumo``, ``netgenerate``, ...)."""
    path = sumo_home() / "bin" / name
    if not path.exists():
        raise SumoError(f"SUMO executable {path} not found (broken eclipse-sumo install?)")
    return str(path)


def run_tool(args: list[str], what: str, cwd: pathlib.Path | None = None) -> None:
    """Runs a SUMO tool; a failure raises SumoError with the tool's stderr."""
    proc = subprocess.run(args, cwd=cwd, env=sumo_env(), capture_output=True, text=True)
    if proc.returncode != 0:
        tail = (proc.stderr or proc.stdout)[-2000:]
        raise SumoError(f"{what} failed (exit {proc.returncode}): {' '.join(args[:3])} ...\n{tail}")


def _netgenerate_args(kind: str, seed: int) -> list[str]:
    common = [
        "--default.lanenumber",
        "2",
        "--sidewalks.guess",
        "--crossings.guess",
        "--bikelanes.guess",
        "--tls.guess",
        "--no-turnarounds",
        "--seed",
        str(seed),
        "--default.speed",
        "13.89",
        "--junctions.corner-detail",
        "5",
    ]
    if kind == "grid":
        return [
            "--grid",
            "--grid.number",
            "4",
            "--grid.length",
            "150",
            "--grid.attach-length",
            "100",
        ] + common
    if kind == "spider":
        return [
            "--spider",
            "--spider.arm-number",
            "6",
            "--spider.circle-number",
            "4",
            "--spider.space-radius",
            "90",
            "--spider.omit-center",
        ] + common
    if kind == "random":
        return [
            "--rand",
            "--rand.iterations",
            "60",
            "--rand.min-distance",
            "80",
            "--rand.max-distance",
            "200",
            "--rand.grid",
        ] + common
    raise ValueError(f"unknown generated network {kind!r}; expected one of {GENERATED}")


def build_network(spec: str, work_dir: pathlib.Path, seed: int) -> tuple[pathlib.Path, str]:
    """Resolves ``--network`` to a net file inside ``work_dir``.

    Args:
      spec: ``grid`` | ``spider`` | ``random`` | a key of ``CITIES`` | a net-file path.
      work_dir: where a generated network is written.
      seed: netgenerate seed (random networks differ per seed; grid/spider do not depend on it).

    Returns:
      (net-file path, short name used in scenario ids and the ``city`` column).
    """
    work_dir = pathlib.Path(work_dir)
    work_dir.mkdir(parents=True, exist_ok=True)
    if spec in GENERATED:
        out = work_dir / f"{spec}.net.xml"
        run_tool(
            [binary("netgenerate")] + _netgenerate_args(spec, seed) + ["-o", str(out)],
            f"netgenerate --{spec}",
        )
        return out, spec
    if spec in CITIES:
        path = sumo_home() / "tools" / CITIES[spec]
        if not path.exists():
            raise SumoError(f"city network {spec!r}: {path} is not in this eclipse-sumo wheel")
        return path, spec
    path = pathlib.Path(spec)
    if not path.is_file() or not (
        path.name.endswith(".net.xml") or path.name.endswith(".net.xml.gz")
    ):
        raise ValueError(
            f"--network {spec!r}: not one of {GENERATED + tuple(CITIES)} and not an "
            "existing *.net.xml[.gz] file"
        )
    local = work_dir / path.name
    if not local.exists():
        shutil.copyfile(path, local)
    return local, path.name.split(".")[0]

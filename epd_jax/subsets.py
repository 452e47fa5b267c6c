"""Evaluation subsets (reference-notes §9.4): id lists, the seeded R20P sample, the C500 construction.

* ``read_id_list(path)``: one scenario id per line (the format of ``shared/data/subsets/*.txt``).
* ``r20p(ids, seed, fraction=0.2)``: a seeded random 20 % sample (sorted input -> same output).
* ``c500(scores, n=500)``: the ``n`` scenes where the constant-velocity baseline has the LOWEST realism
  meta metric (``scores``: scenario id -> metric).
"""

from __future__ import annotations

import pathlib
from typing import Iterable, Mapping

import numpy as np


def read_id_list(path) -> list[str]:
    """Reads a list of scenario ids (blank lines and ``#`` comments ignored); error names the file."""
    p = pathlib.Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"subset file not found: {p}")
    ids = []
    for line in p.read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            ids.append(line)
    if not ids:
        raise ValueError(f"subset file {p} lists no scenario ids")
    if len(set(ids)) != len(ids):
        raise ValueError(f"subset file {p} lists duplicate scenario ids")
    return ids


def r20p(ids: Iterable[str], seed: int = 0, fraction: float = 0.2) -> list[str]:
    """Seeded random sample of ``round(fraction * n)`` ids (at least one), in sorted order."""
    ids = sorted(set(ids))
    if not ids:
        raise ValueError("r20p: no scenario ids to sample from")
    k = max(1, int(round(fraction * len(ids))))
    pick = np.random.default_rng(seed).choice(len(ids), size=k, replace=False)
    return [ids[i] for i in sorted(pick)]


def c500(scores: Mapping[str, float], n: int = 500) -> list[str]:
    """The ``n`` ids with the lowest score (ties broken by id), lowest first."""
    if not scores:
        raise ValueError("c500: no scores")
    order = sorted(scores.items(), key=lambda kv: (kv[1], kv[0]))
    return [k for k, _ in order[:n]]


def resolve(spec: str | None, available: Iterable[str], seed: int = 0) -> tuple[list[str], int]:
    """Resolves a ``--subset`` argument against the ids present in the data.

    None/"all" -> every id; "R20P" -> a seeded 20 % sample; a path -> the listed ids that are present
    (the paper's lists name scenes of the full datasets; a local set holds some of them).

    Returns:
      (ids, number of listed ids that are not present). Raises if nothing remains.
    """
    avail = sorted(set(available))
    if spec in (None, "", "all"):
        return avail, 0
    if spec.upper() == "R20P":
        return r20p(avail, seed), 0
    wanted = read_id_list(spec)
    have = set(avail)
    kept = [i for i in wanted if i in have]
    if not kept:
        raise ValueError(f"subset {spec}: none of its {len(wanted)} ids is in the data")
    return kept, len(wanted) - len(kept)

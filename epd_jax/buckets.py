"""Size buckets: batches padded to a few shapes chosen from the data, not all to the shard caps.

A record is padded to the shard's caps (``SceneSizes.max_agents`` A, ``max_map_elements`` M), with
its real agents in rows ``[:n_a]`` and its real map elements in rows ``[:n_m]`` (data prep writes
them as a prefix). The network is dense and masked over whatever A and M it is given, so a scene
cut to ``[:A_b]`` / ``[:M_b]`` with ``A_b >= n_a`` and ``M_b >= n_m`` gives the same outputs on its
real rows, at the cost of ``A_b`` and ``M_b`` instead of A and M (the edge embeddings are quadratic
in both). A bucket is such a pair (A_b, M_b); every batch holds scenes of one bucket, so each
compiled function (train step, sampler) compiles once per bucket.

Choosing the buckets (``choose``): each scene's smallest candidate shape (powers of two from
``min_size``, capped by the shard caps) on each axis gives its *natural* bucket; while there are
more than ``max_buckets`` of them, the least populated one is merged into the smallest bucket
that contains it, or grown with the bucket whose union with it is smallest (ties: fewer scenes,
then smaller area, then the pair itself, so the result is a function of the counts alone). ``max_buckets=1`` is today's single padded shape (the caps).

Dimension names: A agents, M map elements (the shard caps); A_b, M_b a bucket's.
"""

from __future__ import annotations

import dataclasses
import functools
import zlib
from typing import Mapping, Sequence

import numpy as np

from epd_jax.schema import SceneSizes, fixed_fields


@dataclasses.dataclass(frozen=True)
class Buckets:
    """The padded shapes of a data set and which scenes go where.

    Attributes:
      shapes: the buckets' (A_b, M_b), sorted.
      caps: the shard caps (A, M).
    """

    shapes: tuple[tuple[int, int], ...]
    caps: tuple[int, int]

    def of(self, num_agents: int, num_map: int) -> int:
        """Index of the smallest bucket holding a scene of these counts."""
        best = None
        for i, (a, m) in enumerate(self.shapes):
            if (
                a >= num_agents
                and m >= num_map
                and (best is None or a * m < _area(self.shapes[best]))
            ):
                best = i
        if best is None:
            raise ValueError(
                f"a scene of {num_agents} agents / {num_map} map elements fits no bucket {self.shapes}"
            )
        return best

    def shape_for(self, num_agents: int, num_map: int) -> tuple[int, int]:
        """The padded shape of a batch whose largest scene counts are these: the smallest bucket
        holding them, else the caps (a batch of scenes from different buckets can need more
        agents than one bucket and more map elements than another: one extra compile, bounded)."""
        try:
            return self.shapes[self.of(num_agents, num_map)]
        except ValueError:
            if num_agents > self.caps[0] or num_map > self.caps[1]:
                raise
            return tuple(self.caps)

    def assign(self, num_agents: np.ndarray, num_map: np.ndarray) -> np.ndarray:
        """(N,) bucket index of every scene."""
        return np.array([self.of(int(a), int(m)) for a, m in zip(num_agents, num_map)], np.int64)

    def fingerprint(self) -> int:
        """A 31-bit id of the shapes (stored in a data cursor: a resume under other buckets is
        refused)."""
        return zlib.crc32(repr((self.shapes, self.caps)).encode()) & 0x7FFFFFFF


def _area(shape: tuple[int, int]) -> int:
    return shape[0] * shape[1]


def candidates(cap: int, min_size: int) -> list[int]:
    """Powers of two from ``min_size`` below ``cap``, then ``cap``."""
    out, s = [], max(1, int(min_size))
    while s < cap:
        out.append(s)
        s *= 2
    return out + [int(cap)]


def choose(
    num_agents: Sequence[int],
    num_map: Sequence[int],
    caps: tuple[int, int],
    max_buckets: int = 4,
    min_size: int = 16,
) -> Buckets:
    """Buckets for scenes of these real counts (see the module docstring)."""
    if max_buckets < 1:
        raise ValueError(f"max_buckets must be >= 1, got {max_buckets}")
    ca, cm = candidates(caps[0], min_size), candidates(caps[1], min_size)
    counts: dict[tuple[int, int], int] = {}
    for a, m in zip(num_agents, num_map):
        if a > caps[0] or m > caps[1]:
            raise ValueError(f"a scene of {a} agents / {m} map elements exceeds the caps {caps}")
        key = (next(c for c in ca if c >= a), next(c for c in cm if c >= m))
        counts[key] = counts.get(key, 0) + 1
    if not counts:
        counts[tuple(caps)] = 0
    while len(counts) > max_buckets:
        small = min(counts, key=lambda k: (counts[k], _area(k), k))
        n = counts.pop(small)

        def joined(k, small=small):
            return (max(k[0], small[0]), max(k[1], small[1]))

        other = min(counts, key=lambda k: (_area(joined(k)), k))
        host = joined(other)  # ``other`` itself when it contains ``small``, else grown to
        if host != other:
            counts[host] = counts.get(host, 0) + counts.pop(other)
        counts[host] += n
    return Buckets(tuple(sorted(counts)), (int(caps[0]), int(caps[1])))


@functools.lru_cache(maxsize=None)
def _axes() -> tuple[tuple[str, str], ...]:
    """(field, "agents" | "map") for every fixed field whose first axis is the agent or map axis
    (found by building the field table at two distinct sizes and seeing which axis moves)."""
    probe = SceneSizes(max_agents=1009, max_map_elements=1013)
    out = []
    for name, (_, shape) in fixed_fields(probe).items():
        if shape and shape[0] == 1009:
            out.append((name, "agents"))
        elif shape and shape[0] == 1013:
            out.append((name, "map"))
    return tuple(out)


def slice_to(
    arrays: Mapping[str, np.ndarray], shape: tuple[int, int], batched: bool = True
) -> dict:
    """Fields cut to a bucket: agent fields to their first A_b rows, map fields to their first
    M_b (after the leading B axis when ``batched``, else of one record); other fields (and the
    variable ones of a record) as they are. The rows cut off must be padding (the bucket
    assignment guarantees it)."""
    a_b, m_b = shape
    lead = (slice(None),) if batched else ()
    out = dict(arrays)
    for name, axis in _axes():
        if name in out:
            out[name] = np.asarray(out[name])[
                lead + (slice(None, a_b if axis == "agents" else m_b),)
            ]
    return out

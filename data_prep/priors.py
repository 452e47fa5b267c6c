"""Published trajectory priors: loading, validation and the derived matrices (reference-notes §2.2-2.4).

The priors are the results of an empirical-Bayes analysis of monomial trajectory models, one JSON file
per (dataset, family, horizon): ``<priors_dir>/<dataset>/<family>/<family>_<k>s.json``. Only the 5 s
files (degree-5 entries, history tracker) and the 6 s files (degree-6 entries, future fit) are used;
``load_priors(..., hist_degree=, fut_degree=)`` reads other entries of the same files (ablations).

Derived quantities:
  * ``monomial_prior``: the interleaved ``[c0x, c0y, c1x, c1y, ...]`` prior covariance of the monomial
    coefficients with an intercept block ``intercept_var * I`` (1e8 for the future regression).
  * ``bernstein_history_prior``: the same with intercept 1e-3, time-normalised by the 4.9 s horizon,
    mapped to Bernstein control points and with the control-point order reversed (an "ends at 0" prior:
    tau = 1 is the present in the history parametrisation).
  * ``NoiseModel``: the position observation-noise parameters of a family (see ``data_prep.noise``).

Dimension letters: d polynomial degree, P = d + 1 control points.

References: reference-notes §2.2-2.4; Yao et al., "EP-Diffuser", IEEE RA-L 2025.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import pathlib
from typing import Any

import numpy as np

from epd_jax import polynomials

# reference-notes §2.2. Index order is used by the vectorised fitters (family index arrays).
FAMILIES = ("vehicle", "pedestrian", "cyclist", "ego")
HIST_PRIOR_SECONDS = 5  # <family>_5s.json, degree-5 entry
FUT_PRIOR_SECONDS = 6  # <family>_6s.json, degree-6 entry
HIST_PRIOR_INTERCEPT_VAR = 1e-3
FUT_PRIOR_INTERCEPT_VAR = 1e8

# object_type indices of epd_jax.schema.AGENT_TYPES.
_PEDESTRIAN = (1,)
_CYCLIST = (2, 3, 8)  # motorcyclist, cyclist, riderless_bicycle

_HOW_TO_GET = (
    "Expected layout: <priors_dir>/<dataset>/<family>/<family>_<k>s.json for family in "
    f"{FAMILIES} and k in (5, 6). The published EP-Diffuser priors can be used as they are (a copy "
    "lives in shared/data/priors), or estimate new ones from raw data with "
    "`python -m data_prep priors --raw RAW_DIR --out <priors_dir>/<dataset>` (it writes this format)."
)


class PriorsError(ValueError):
    """Missing or malformed prior file; the message names the file, the problem and how to fix it."""


def family_of(object_type: int, is_av: bool) -> str:
    """Prior family of an agent (reference-notes §2.2).

    Args:
      object_type: index into ``epd_jax.schema.AGENT_TYPES``.
      is_av: whether the agent is the AV / SDC (always ``ego``).

    Returns:
      One of ``FAMILIES``. Everything not pedestrian or two-wheeled (bus, static, background,
      construction, unknown) is ``vehicle``.
    """
    if is_av:
        return "ego"
    t = int(object_type)
    if t in _PEDESTRIAN:
        return "pedestrian"
    if t in _CYCLIST:
        return "cyclist"
    return "vehicle"


def families_of(object_type, av_index: int) -> np.ndarray:
    """Vectorised ``family_of`` for a scene.

    Args:
      object_type: (A,) object-type indices.
      av_index: row of the AV.

    Returns:
      (A,) array of family names (str).
    """
    types = np.asarray(object_type).reshape(-1)
    if not 0 <= int(av_index) < types.shape[0]:
        raise ValueError(f"av_index {av_index} out of range for {types.shape[0]} agents")
    return np.array([family_of(t, i == int(av_index)) for i, t in enumerate(types)])


@dataclasses.dataclass(frozen=True)
class NoiseModel:
    """Position observation-noise parameters of one family at one degree (reference-notes §2.4).

    Attributes:
      kind: ``"ego"`` (constant covariance) or ``"polar"`` (range/bearing model relative to the AV).
      ego_cov: (2, 2) constant covariance ``[[B_diag, B_by_diag], [B_by_diag, B_diag]]`` (ego only).
      range_coeffs: (3,) beta0, beta1, beta2 of the range variance ``b0 + b1 r + b2 r^2`` (polar only).
      bearing_var: bearing variance B_theta in rad^2 (polar only).
      const_var: isotropic variance B_const in m^2 (polar only).
    """

    kind: str
    ego_cov: np.ndarray | None = None
    range_coeffs: np.ndarray | None = None
    bearing_var: float = 0.0
    const_var: float = 0.0


@dataclasses.dataclass(frozen=True)
class FamilyPriors:
    """Everything one family contributes to the fits.

    Attributes:
      family: one of ``FAMILIES``.
      hist_cov: (2PH, 2PH) Bernstein history prior (4.9 s, reversed cp order; (12, 12) at the
        default degree 5, PH = hist_degree + 1).
      hist_noise: position noise from the hist_degree entry of the 5 s file (tracker).
      fut_cov: (2PF, 2PF) monomial regression prior (seconds, 1e8 intercept), interleaved ((14, 14)
        at the default degree 6, PF = fut_degree + 1).
      fut_noise: position noise from the fut_degree entry of the 6 s file (future fit).
      fut_precision: (2PF, 2PF) inverse of ``fut_cov`` (the regression adds it to the data
        information).
    """

    family: str
    hist_cov: np.ndarray
    hist_noise: NoiseModel
    fut_cov: np.ndarray
    fut_noise: NoiseModel
    fut_precision: np.ndarray


@dataclasses.dataclass(frozen=True)
class Priors:
    """The priors of one dataset, as read from disk.

    Attributes:
      dataset: the dataset sub-folder (``argoverse2`` | ``waymo`` | ...).
      root: the ``priors_dir`` given to ``load_priors``.
      families: family name -> ``FamilyPriors``.
      file_sha256: relative file path (``<dataset>/<family>/<file>``) -> sha256 of its bytes.
      sha256: stable identity: sha256 over the sorted (relative path, file sha256) pairs.
      hist_degree: degree of the entries read from the 5 s files (history tracker).
      fut_degree: degree of the entries read from the 6 s files (future fit).
    """

    dataset: str
    root: str
    families: dict[str, FamilyPriors]
    file_sha256: dict[str, str]
    sha256: str
    hist_degree: int = polynomials.HIST_DEGREE
    fut_degree: int = polynomials.FUT_DEGREE

    def __getitem__(self, family: str) -> FamilyPriors:
        if family not in self.families:
            raise KeyError(f"unknown prior family {family!r}; expected one of {FAMILIES}")
        return self.families[family]

    def identity(self) -> dict[str, Any]:
        """JSON-serialisable identity of the priors used (for shard manifests).

        The entries read depend on the degrees: non-default ones are recorded (``degrees``), the
        default identity is unchanged."""
        out = {"dataset": self.dataset, "sha256": self.sha256, "files": dict(self.file_sha256)}
        if (self.hist_degree, self.fut_degree) != (polynomials.HIST_DEGREE, polynomials.FUT_DEGREE):
            out["degrees"] = {"hist": self.hist_degree, "fut": self.fut_degree}
        return out


def interleave_coefficients(a_matrix: np.ndarray, intercept_var: float) -> np.ndarray:
    """Re-orders an ``A_list`` covariance to interleaved order and adds the intercept block.

    Args:
      a_matrix: (2d, 2d) covariance of ``[x1..xd, y1..yd]`` (orders 1..d, no constant term).
      intercept_var: variance of the (c0x, c0y) block (its cross-covariances are 0).

    Returns:
      (2(d+1), 2(d+1)) covariance of ``[c0x, c0y, c1x, c1y, ..., cdx, cdy]``.
    """
    a = np.asarray(a_matrix, dtype=np.float64)
    d = a.shape[0] // 2
    # Position in the interleaved vector of A_list entry j:
    # x_k (j = k-1) -> 2k, y_k (j = d+k-1) -> 2k+1.
    k = np.arange(1, d + 1)
    dest = np.concatenate([2 * k, 2 * k + 1])
    out = np.zeros((2 * (d + 1), 2 * (d + 1)))
    out[0, 0] = out[1, 1] = float(intercept_var)
    out[np.ix_(dest, dest)] = a
    return out


def monomial_prior(
    a_matrix: np.ndarray, intercept_var: float = FUT_PRIOR_INTERCEPT_VAR
) -> np.ndarray:
    """Monomial regression prior (reference-notes §2.3): interleaved, intercept ``intercept_var * I``.

    Returns:
      (2(d+1), 2(d+1)) float64, for coefficients of time in seconds.
    """
    return interleave_coefficients(a_matrix, intercept_var)


def reverse_cp_order(cov: np.ndarray) -> np.ndarray:
    """Reverses the control-point order (cp k <-> cp n-k) of an interleaved (2P, 2P) covariance."""
    p = cov.shape[-1] // 2
    idx = (2 * np.arange(p)[::-1, None] + np.arange(2)[None, :]).reshape(-1)
    return cov[..., idx[:, None], idx[None, :]]


def bernstein_history_prior(
    a_matrix: np.ndarray,
    horizon: float = polynomials.HIST_HORIZON,
    intercept_var: float = HIST_PRIOR_INTERCEPT_VAR,
) -> np.ndarray:
    """Bernstein control-point prior of the history tracker (reference-notes §2.3).

    Monomial prior in seconds (intercept ``intercept_var``) -> coefficients of tau = t / horizon
    (coefficient k scaled by horizon^k) -> Bernstein control points -> reversed cp order.

    Args:
      a_matrix: (2d, 2d) ``A_list[d-1]``.
      horizon: history window in seconds.
      intercept_var: intercept variance.

    Returns:
      (2(d+1), 2(d+1)) float64 covariance of interleaved control points, oldest -> newest.
    """
    mono = interleave_coefficients(a_matrix, intercept_var)
    degree = mono.shape[0] // 2 - 1
    cov = polynomials.monomial_to_bernstein_cov(mono, degree, horizon)
    return reverse_cp_order(cov)


# ------------------------------------------------------------------------------------------------
# Loading and validation.


def _fail(path: pathlib.Path, problem: str) -> PriorsError:
    return PriorsError(f"prior file {path}: {problem}. {_HOW_TO_GET}")


def _as_matrix(path: pathlib.Path, value: Any, shape: tuple[int, ...], what: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise _fail(path, f"{what} is not numeric ({e})") from None
    if arr.size != int(np.prod(shape)):
        raise _fail(path, f"{what} has shape {arr.shape}, expected {shape}")
    arr = arr.reshape(shape)
    if not np.all(np.isfinite(arr)):
        raise _fail(path, f"{what} contains non-finite values")
    return arr


def _read_entry(path: pathlib.Path, degree: int, ego: bool) -> tuple[np.ndarray, NoiseModel, str]:
    """Reads ``A_list[degree-1]`` and ``B_list[degree-1]`` of one prior file, validated.

    Returns:
      (2d, 2d) prior covariance, the noise model and the sha256 of the bytes parsed.
    """
    if not path.is_file():
        raise _fail(path, "missing")
    raw = path.read_bytes()
    try:
        doc = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise _fail(path, f"not valid JSON ({e})") from None
    if not isinstance(doc, dict):
        raise _fail(path, f"top level is {type(doc).__name__}, expected an object")
    for key in ("A_list", "B_list"):
        if key not in doc:
            raise _fail(path, f"key {key!r} missing")
        if not isinstance(doc[key], list) or len(doc[key]) < degree:
            has = (
                f"; it has {len(doc[key])}, too few for degree {degree}"
                if isinstance(doc[key], list)
                else ""
            )
            raise _fail(
                path,
                f"{key} must be a list with >= {degree} entries (degree {degree} is "
                f"entry {degree - 1}){has}",
            )
    if "degree" in doc:
        degrees = doc["degree"]
        if (
            not isinstance(degrees, list)
            or len(degrees) < degree
            or int(degrees[degree - 1]) != degree
        ):
            raise _fail(
                path, f"degree list {degrees!r} does not have {degree} at index {degree - 1}"
            )

    a = _as_matrix(
        path, doc["A_list"][degree - 1], (2 * degree, 2 * degree), f"A_list[{degree - 1}]"
    )
    if not np.allclose(a, a.T, rtol=1e-8, atol=1e-10 * np.abs(a).max()):
        raise _fail(path, f"A_list[{degree - 1}] is not symmetric")
    try:
        np.linalg.cholesky(a)
    except np.linalg.LinAlgError:
        raise _fail(path, f"A_list[{degree - 1}] is not positive definite") from None

    b = doc["B_list"][degree - 1]
    if not isinstance(b, dict):
        raise _fail(path, f"B_list[{degree - 1}] is {type(b).__name__}, expected an object")
    needed = ("B_diag", "B_by_diag") if ego else ("B_d", "B_theta", "B_const")
    missing = [k for k in needed if k not in b]
    if missing:
        raise _fail(
            path,
            f"B_list[{degree - 1}] lacks {missing} (has {sorted(b)}); "
            f"{'ego' if ego else 'non-ego'} files need {list(needed)}",
        )
    if ego:
        diag = float(_as_matrix(path, b["B_diag"], (1,), "B_diag")[0])
        off = float(_as_matrix(path, b["B_by_diag"], (1,), "B_by_diag")[0])
        cov = np.array([[diag, off], [off, diag]])
        if diag <= 0 or abs(off) >= diag:
            raise _fail(
                path, f"ego covariance [[{diag}, {off}], [{off}, {diag}]] is not positive definite"
            )
        noise = NoiseModel(kind="ego", ego_cov=cov)
    else:
        beta = _as_matrix(path, b["B_d"], (3,), "B_d")
        theta = float(_as_matrix(path, b["B_theta"], (1,), "B_theta")[0])
        const = float(_as_matrix(path, b["B_const"], (1,), "B_const")[0])
        if beta[0] + const <= 0 or theta < 0 or const < 0:
            raise _fail(
                path,
                f"noise variances must be non-negative with a positive floor, got "
                f"B_d={beta.tolist()}, B_theta={theta}, B_const={const}",
            )
        noise = NoiseModel(kind="polar", range_coeffs=beta, bearing_var=theta, const_var=const)
    return a, noise, hashlib.sha256(raw).hexdigest()


def prior_file(priors_dir, dataset: str, family: str, seconds: int) -> pathlib.Path:
    """Path of ``<priors_dir>/<dataset>/<family>/<family>_<seconds>s.json``."""
    return pathlib.Path(priors_dir) / dataset / family / f"{family}_{seconds}s.json"


def load_priors(
    priors_dir: str | os.PathLike,
    dataset: str,
    hist_degree: int = polynomials.HIST_DEGREE,
    fut_degree: int = polynomials.FUT_DEGREE,
) -> Priors:
    """Loads and validates the 5 s and 6 s prior files of every family of a dataset.

    Args:
      priors_dir: folder holding ``<dataset>/<family>/<family>_<k>s.json``.
      dataset: ``argoverse2`` | ``waymo`` (or any folder written by ``data_prep priors``).
      hist_degree: degree of the history tracker: entry ``hist_degree - 1`` of the 5 s files
        (5, reference-notes §2.3; other values for degree ablations).
      fut_degree: degree of the future fit: entry ``fut_degree - 1`` of the 6 s files (6).

    Returns:
      ``Priors`` with the derived matrices of every family and a sha256 identity of the files read.

    Raises:
      PriorsError: a file is missing or malformed (the message names it and says how to get priors).
    """
    hist_deg = polynomials.check_degree(hist_degree, "hist_degree")
    fut_deg = polynomials.check_degree(fut_degree, "fut_degree")
    root = pathlib.Path(priors_dir)
    if not (root / dataset).is_dir():
        raise PriorsError(f"prior folder {root / dataset} does not exist. {_HOW_TO_GET}")
    families: dict[str, FamilyPriors] = {}
    file_sha: dict[str, str] = {}
    for fam in FAMILIES:
        ego = fam == "ego"
        entries = {}
        for seconds, degree in ((HIST_PRIOR_SECONDS, hist_deg), (FUT_PRIOR_SECONDS, fut_deg)):
            path = prior_file(root, dataset, fam, seconds)
            a, noise, sha = _read_entry(path, degree, ego)
            entries[seconds] = (a, noise)
            file_sha[f"{dataset}/{fam}/{path.name}"] = sha
        a_hist, noise_hist = entries[HIST_PRIOR_SECONDS]
        a_fut, noise_fut = entries[FUT_PRIOR_SECONDS]
        fut_cov = monomial_prior(a_fut, FUT_PRIOR_INTERCEPT_VAR)
        families[fam] = FamilyPriors(
            family=fam,
            hist_cov=bernstein_history_prior(a_hist),
            hist_noise=noise_hist,
            fut_cov=fut_cov,
            fut_noise=noise_fut,
            fut_precision=np.linalg.inv(fut_cov),
        )
    digest = hashlib.sha256()
    for name in sorted(file_sha):
        digest.update(f"{name}\0{file_sha[name]}\n".encode())
    return Priors(
        dataset=dataset,
        root=str(root),
        families=families,
        file_sha256=file_sha,
        sha256=digest.hexdigest(),
        hist_degree=hist_deg,
        fut_degree=fut_deg,
    )


def degree_of_priors(mats: np.ndarray, asked, kind: str) -> int:
    """Polynomial degree of stacked (..., 2P, 2P) interleaved prior matrices, checked against an
    asked degree.

    Args:
      mats: the per-agent history covariances or future precisions.
      asked: the degree the caller expects, or None (take the priors').
      kind: "history" (``hist_degree``) or "future" (``fut_degree``), for the messages.

    Raises:
      ValueError: a malformed shape, or ``asked`` differing from the priors' degree (the message
        says how to load priors of that degree).
    """
    n = mats.shape[-1]
    if n % 2 or n < 4 or mats.shape[-2] != n:
        raise ValueError(
            f"{kind} prior matrices have shape {mats.shape}, expected (..., 2P, 2P) "
            "with P >= 2 control points"
        )
    degree = n // 2 - 1
    if asked is not None and polynomials.check_degree(asked, f"{kind} degree") != degree:
        key = {"history": "hist_degree", "future": "fut_degree"}[kind]
        raise ValueError(
            f"{kind} degree {asked} asked, but the priors hold degree-{degree} "
            f"{kind} matrices; load them with load_priors(..., {key}={asked})"
        )
    return degree

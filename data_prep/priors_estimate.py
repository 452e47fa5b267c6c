"""Empirical-Bayes estimation of trajectory priors and observation-noise parameters (reference-notes §2.3-2.4).

For one agent family and one horizon k seconds, a *window* is a stretch of n = round(k / dt) + 1
consecutive observed steps of one track. Relative to its first observed position p_0 the positions
at t_i = 0.1 .. k are modelled as a monomial polynomial without constant term plus noise:

    z_i = p_obs(t_i) - p_obs(t_0) = sum_{j=1..d} a_j t_i^j + e_i - e_0,
    a = [x1..xd, y1..yd] ~ N(0, A),   e_i ~ N(0, Sigma_i)   (Sigma_i: §2.4 ego or polar model).

Integrating the coefficients out gives a Gaussian marginal for the stacked window
z = [x_1..x_n, y_1..y_n] (the x block then the y block, n = samples after the start):

    Cov(z) = Phi A Phi^T + blockdiag_i(Sigma_i) + 1 1^T (x) Sigma_0,     Phi = I_2 (x) V,  V[i, j] = t_i^j.

The ``1 1^T (x) Sigma_0`` term is the start point's own noise, shared by every sample of the window
because the window is expressed relative to the *observed* start. A and the noise parameters are
found by maximising the summed log marginal likelihood with optax Adam (A = L L^T with L lower
triangular and a log-diagonal, expressed in normalised time tau = t / k so all coefficients are in
metres; variances log-parametrised). Everything runs in float64 (``jax.enable_x64``): the window
covariances span ~1e3 m^2 of motion down to ~1e-4 m^2 of noise.

Output: one JSON per family and horizon, ``<out>/<family>/<family>_<k>s.json``, with the keys of the
published files (§2.3): ``degree``, ``A_list``, ``B_list``, ``losses`` (mean negative log marginal
likelihood per window), ``aic_scores`` (= loss + p), ``bic_scores`` (= loss + p ln(n) / 2, n = samples
per window; the published files follow these two conventions exactly), the ``best_*`` entries, and
the optimiser bookkeeping (``lr``, ``optimizer``, ``epochs``, ``best_epochs``, ``batch_size``) plus
``num_windows`` / ``num_tracks`` / ``dataset``.

Dimension letters: W windows, n samples per window after its start, d polynomial degree.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import pathlib
from typing import Callable, Iterable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax

from data_prep import priors_cli
from data_prep.priors import family_of
from data_prep.raw import RawDataError, RawScene

FAMILIES = ("ego", "vehicle", "pedestrian", "cyclist")
_LOG_2PI = math.log(2.0 * math.pi)


@dataclasses.dataclass
class Windows:
    """Trajectory windows of one family and horizon (numpy float64).

    Attributes:
      times: (W, n) seconds since the window start (t_1 .. t_n).
      rel: (W, n, 2) observed positions minus the observed start position.
      ego_delta: (W, n + 1, 2) object minus AV position at every step of the window (start first);
        zeros for the ego family (unused there).
      ego_heading: (W, n + 1) AV heading (rad) at every step of the window.
      num_tracks: number of distinct tracks the windows come from.
    """

    times: np.ndarray
    rel: np.ndarray
    ego_delta: np.ndarray
    ego_heading: np.ndarray
    num_tracks: int = 0

    @property
    def num_windows(self) -> int:
        return int(self.rel.shape[0])

    @property
    def num_samples(self) -> int:
        return int(self.rel.shape[1])

    @staticmethod
    def concatenate(parts: Sequence["Windows"]) -> "Windows":
        parts = [p for p in parts if p.num_windows > 0]
        if not parts:
            raise ValueError("no windows to concatenate")
        return Windows(
            times=np.concatenate([p.times for p in parts]),
            rel=np.concatenate([p.rel for p in parts]),
            ego_delta=np.concatenate([p.ego_delta for p in parts]),
            ego_heading=np.concatenate([p.ego_heading for p in parts]),
            num_tracks=sum(p.num_tracks for p in parts),
        )


def scene_windows(
    scene: RawScene, horizon_s: float, stride_steps: int = 10, dt: float = 0.1
) -> dict[str, Windows]:
    """Cut every track of a scene into windows of ``horizon_s`` seconds.

    A window is n + 1 = round(horizon_s / dt) + 1 consecutive valid steps; for non-ego tracks the AV
    must be valid at those steps too (the noise model is relative to the AV). Windows start every
    ``stride_steps`` steps inside each fully valid run (overlapping windows are allowed: the
    estimator treats them as independent, which weights long tracks more but does not bias A).

    Returns:
      family -> Windows (families without any window are absent).
    """
    n = int(round(horizon_s / dt))
    tr = scene.tracks
    ts = np.asarray(scene.timestamps, dtype=np.float64)
    av = scene.av_index
    av_valid = tr.valid[av]
    out: dict[str, list[Windows]] = {}
    for a in range(tr.num_tracks):
        is_av = a == av
        fam = family_of(tr.object_type[a], is_av)
        ok = tr.valid[a] & (av_valid | is_av)
        starts = _window_starts(ok, n + 1, stride_steps)
        if not starts:
            continue
        idx = np.asarray(starts)[:, None] + np.arange(n + 1)[None, :]  # (W, n+1)
        pos = tr.position[a][idx]  # (W, n+1, 2)
        times = ts[idx[:, 1:]] - ts[idx[:, :1]]
        if is_av:
            delta = np.zeros_like(pos)
        else:
            delta = pos - tr.position[av][idx]
        w = Windows(
            times=times,
            rel=pos[:, 1:] - pos[:, :1],
            ego_delta=delta,
            ego_heading=tr.heading[av][idx],
            num_tracks=1,
        )
        out.setdefault(fam, []).append(w)
    return {f: Windows.concatenate(ws) for f, ws in out.items()}


def _window_starts(ok: np.ndarray, length: int, stride: int) -> list[int]:
    """Start indices of windows of ``length`` all-True steps, every ``stride`` steps per run."""
    starts, t, T = [], 0, len(ok)
    while t < T:
        if not ok[t]:
            t += 1
            continue
        end = t
        while end < T and ok[end]:
            end += 1
        starts.extend(range(t, end - length + 1, max(1, stride)))
        t = end
    return starts


# ---------------------------------------------------------------- noise models (jnp, any leading shape)


def polar_noise_cov(delta, ego_heading, beta, b_theta, b_const):
    """reference-notes §2.4 polar (lidar-like) position covariance in the global frame.

    Args:
      delta: (..., 2) object minus AV position.
      ego_heading: (...,) AV heading.
      beta: (3,) beta0, beta1, beta2 of sigma_r^2 = beta0 + beta1 r + beta2 r^2.
      b_theta, b_const: scalars, bearing variance and isotropic variance.
    Returns:
      (..., 2, 2) covariance.
    """
    r2 = jnp.sum(delta * delta, axis=-1)
    r = jnp.sqrt(r2 + 1e-12)
    bearing = jnp.arctan2(delta[..., 1], delta[..., 0]) - ego_heading
    c, s = jnp.cos(bearing), jnp.sin(bearing)
    sr2 = beta[0] + beta[1] * r + beta[2] * r2
    sa2 = b_theta * r2
    lon = sr2 * c * c + sa2 * s * s + b_const
    lat = sr2 * s * s + sa2 * c * c + b_const
    off = (sr2 - sa2) * s * c
    ego_cov = jnp.stack([jnp.stack([lon, off], -1), jnp.stack([off, lat], -1)], -2)
    ch, sh = jnp.cos(ego_heading), jnp.sin(ego_heading)
    rot = jnp.stack([jnp.stack([ch, -sh], -1), jnp.stack([sh, ch], -1)], -2)
    return rot @ ego_cov @ jnp.swapaxes(rot, -1, -2)


def ego_noise_cov(b_diag, b_by_diag, shape):
    """reference-notes §2.4 ego covariance [[B_diag, B_by_diag], [B_by_diag, B_diag]] broadcast to
    ``shape + (2, 2)``."""
    m = jnp.stack([jnp.stack([b_diag, b_by_diag]), jnp.stack([b_by_diag, b_diag])])
    return jnp.broadcast_to(m, tuple(shape) + (2, 2))


# ---------------------------------------------------------------- parameters


def num_params(degree: int, family: str) -> int:
    """Free parameters: the symmetric 2d x 2d A plus 2 (ego) or 5 (polar) noise parameters."""
    return degree * (2 * degree + 1) + (2 if family == "ego" else 5)


def _unpack_chol(lvec, m):
    """Lower-triangular L (m, m) from its packed vector, the diagonal stored as logs."""
    rows, cols = np.tril_indices(m)
    L = jnp.zeros((m, m), dtype=lvec.dtype).at[rows, cols].set(lvec)
    return L - jnp.diag(jnp.diagonal(L)) + jnp.diag(jnp.exp(jnp.diagonal(L)))


def _scale_vector(degree: int, horizon: float) -> np.ndarray:
    """S with a = S * b: monomial coefficients a in seconds from normalised-time ones b (tau = t/k)."""
    s = horizon ** -np.arange(1, degree + 1, dtype=np.float64)
    return np.concatenate([s, s])


def params_to_noise(params, family: str) -> dict:
    """Unconstrained noise parameters -> the §2.4 parameters (jnp scalars / (3,))."""
    if family == "ego":
        diag = jnp.exp(params["noise"][0])
        return {"B_diag": diag, "B_by_diag": diag * jnp.tanh(params["noise"][1])}
    v = jnp.exp(params["noise"])
    return {"B_d": v[:3], "B_theta": v[3], "B_const": v[4]}


def params_to_prior(params, family: str, degree: int, horizon: float) -> dict:
    """Unconstrained parameters -> {"A": (2d, 2d) in seconds, "B": noise dict} (jnp)."""
    s = jnp.asarray(_scale_vector(degree, horizon))
    L = _unpack_chol(params["L"], 2 * degree)
    return {"A": (L @ L.T) * s[:, None] * s[None, :], "B": params_to_noise(params, family)}


def prior_to_params(A: np.ndarray, B: dict, family: str, degree: int, horizon: float) -> dict:
    """Inverse of ``params_to_prior`` (numpy). B in the JSON layout or as plain floats."""
    s = _scale_vector(degree, horizon)
    A_tau = np.asarray(A, dtype=np.float64) / s[:, None] / s[None, :]
    L = np.linalg.cholesky(0.5 * (A_tau + A_tau.T))
    L[np.diag_indices_from(L)] = np.log(np.diagonal(L))
    lvec = L[np.tril_indices(2 * degree)]
    flat = {k: np.ravel(np.asarray(v, dtype=np.float64)) for k, v in B.items()}
    if family == "ego":
        diag = float(flat["B_diag"][0])
        noise = np.array([np.log(diag), np.arctanh(float(flat["B_by_diag"][0]) / diag)])
    else:
        noise = np.log(np.concatenate([flat["B_d"], flat["B_theta"], flat["B_const"]]))
    return {"L": jnp.asarray(lvec), "noise": jnp.asarray(noise)}


# ---------------------------------------------------------------- marginal likelihood


def window_nll(
    chol_tau, noise: dict, family: str, horizon: float, times, rel, ego_delta, ego_heading
):
    """Negative log marginal likelihood of each window (jnp).

    The window covariance is C = D + U K U^T with D = blockdiag_i(Sigma_i) (2 x 2 per sample),
    U_i = [I_2, I_2 (x) v_i] (start-point noise, then the coefficients; v_i = [tau_i .. tau_i^d]) and
    K = blockdiag(Sigma_0, A_tau). With K = Lk Lk^T the Woodbury identity and the determinant
    lemma reduce everything to (2 + 2d)-sized Cholesky factorisations:
      z^T C^-1 z = z^T D^-1 z - |Cm^-1 Lk^T U^T D^-1 z|^2,  Cm = chol(I + Lk^T U^T D^-1 U Lk),
      log det C = sum_i log det Sigma_i + 2 sum log diag Cm.

    Args:
      chol_tau: (2d, 2d) lower Cholesky factor of A in normalised time tau = t / horizon
        (A_tau = S^-1 A S^-1, S = diag(horizon^-j) for x and y).
      noise: {"B_diag", "B_by_diag"} (ego) or {"B_d": (3,), "B_theta", "B_const"} (others).
      times: (W, n); rel: (W, n, 2); ego_delta: (W, n + 1, 2); ego_heading: (W, n + 1).
    Returns:
      (W,) NLL per window.
    """
    W, n = times.shape
    m2 = chol_tau.shape[0]
    d = m2 // 2
    if family == "ego":
        sig = ego_noise_cov(noise["B_diag"], noise["B_by_diag"], (W, n + 1))
    else:
        sig = polar_noise_cov(
            ego_delta, ego_heading, noise["B_d"], noise["B_theta"], noise["B_const"]
        )
    s_i = sig[:, 1:]  # (W, n, 2, 2)
    det = s_i[..., 0, 0] * s_i[..., 1, 1] - s_i[..., 0, 1] * s_i[..., 1, 0]
    adj = jnp.stack(
        [
            jnp.stack([s_i[..., 1, 1], -s_i[..., 0, 1]], -1),
            jnp.stack([-s_i[..., 1, 0], s_i[..., 0, 0]], -1),
        ],
        -2,
    )
    d_inv = adj / det[..., None, None]
    powers = jnp.arange(1, d + 1, dtype=times.dtype)
    v = (times / horizon)[:, :, None] ** powers[None, None, :]  # (W, n, d)
    # U^T D^-1 U and U^T D^-1 z from the structure U_i = [I_2, I_2 (x) v_i]: the coefficient block
    # is sum_i D_i^-1[b, c] v_ij v_ik (4 d^2 products per sample instead of (2 + 2d)^2 x 4).
    dz = jnp.einsum("wnab,wnb->wna", d_inv, rel)  # (W, n, 2)
    g00 = jnp.sum(d_inv, axis=1)  # (W, 2, 2)
    g0c = jnp.einsum("wnac,wnk->wack", d_inv, v).reshape(W, 2, m2)
    gcc = jnp.einsum("wnbc,wnj,wnk->wbjck", d_inv, v, v).reshape(W, m2, m2)
    g = jnp.concatenate(
        [jnp.concatenate([g00, g0c], -1), jnp.concatenate([jnp.swapaxes(g0c, 1, 2), gcc], -1)], 1
    )
    h = jnp.concatenate([jnp.sum(dz, axis=1), jnp.einsum("wnb,wnj->wbj", dz, v).reshape(W, m2)], -1)
    quad_d = jnp.sum(rel * dz, axis=(1, 2))
    l0 = jnp.linalg.cholesky(sig[:, 0])  # (W, 2, 2)
    lk = jnp.zeros((W, 2 + m2, 2 + m2), dtype=times.dtype)
    lk = lk.at[:, :2, :2].set(l0).at[:, 2:, 2:].set(jnp.broadcast_to(chol_tau, (W, m2, m2)))
    lkt = jnp.swapaxes(lk, 1, 2)
    mm = lkt @ g @ lk + jnp.eye(2 + m2, dtype=times.dtype)[None]
    cm = jnp.linalg.cholesky(mm)
    b = jnp.einsum("wkm,wm->wk", lkt, h)
    a = jax.scipy.linalg.solve_triangular(cm, b[..., None], lower=True)[..., 0]
    quad = quad_d - jnp.sum(a * a, -1)
    logdet = jnp.sum(jnp.log(det), -1) + 2.0 * jnp.sum(
        jnp.log(jnp.diagonal(cm, axis1=-2, axis2=-1)), -1
    )
    return 0.5 * (quad + logdet + 2 * n * _LOG_2PI)


def mean_nll(A: np.ndarray, B: dict, family: str, windows: Windows, horizon: float) -> float:
    """Mean NLL per window of ``windows`` under a prior given in the JSON layout (numpy in/out).

    Args:
      A: (2d, 2d) coefficient covariance in seconds, [x1..xd, y1..yd] order.
      B: noise parameters in the JSON layout.
      horizon: window length in seconds (only rescales time; the value does not depend on it).
    """
    A = np.asarray(A, dtype=np.float64)
    degree = A.shape[0] // 2
    with jax.enable_x64(True):
        params = prior_to_params(A, B, family, degree, horizon)
        chol = _unpack_chol(params["L"], 2 * degree)
        nll = _window_nll_jit(
            chol,
            params_to_noise(params, family),
            family,
            horizon,
            *(jnp.asarray(x) for x in _arrays(windows)),
        )
        return float(jnp.mean(nll))


# jit: scoring entry point (eager dispatch of the batched factorisations is ~10x slower).
_window_nll_jit = jax.jit(window_nll, static_argnames=("family", "horizon"))


def _arrays(w: Windows):
    return (w.times, w.rel, w.ego_delta, w.ego_heading)


# ---------------------------------------------------------------- fitting


@dataclasses.dataclass(frozen=True)
class FitSettings:
    """Optimiser settings (the published files used Adam, 100-200 epochs, batch 128-1024)."""

    steps: int = priors_cli.DEFAULT_STEPS
    learning_rate: float = 0.05
    final_learning_rate: float = 0.005
    batch_size: int = priors_cli.DEFAULT_BATCH_SIZE
    seed: int = 0


def _initial_params(windows: Windows, family: str, degree: int, horizon: float) -> dict:
    """Moment-based start: per-window least-squares coefficients -> A, residual variance -> noise."""
    tau = windows.times / horizon
    V = tau[:, :, None] ** np.arange(1, degree + 1)[None, None, :]  # (W, n, d)
    coefs, res = [], []
    for w in range(windows.num_windows):
        c, *_ = np.linalg.lstsq(V[w], windows.rel[w], rcond=None)  # (d, 2)
        coefs.append(np.concatenate([c[:, 0], c[:, 1]]))
        res.append(windows.rel[w] - V[w] @ c)
    coefs = np.asarray(coefs)
    A_tau = coefs.T @ coefs / max(1, len(coefs)) + 1e-4 * np.eye(2 * degree)
    # Residual variance underestimates the noise (the fit absorbs some); floor keeps logs finite.
    rv = max(
        float(np.mean(np.square(res))) * windows.num_samples / max(1, windows.num_samples - degree),
        1e-6,
    )
    s = _scale_vector(degree, horizon)
    A = A_tau * s[:, None] * s[None, :]
    if family == "ego":
        B = {"B_diag": [rv], "B_by_diag": [0.0]}
    else:
        r = float(np.median(np.linalg.norm(windows.ego_delta, axis=-1))) + 1.0
        B = {
            "B_d": [0.3 * rv, 0.1 * rv / r, 0.1 * rv / r**2],
            "B_theta": [0.1 * rv / r**2],
            "B_const": [0.3 * rv],
        }
    return prior_to_params(A, B, family, degree, horizon)


_ADAM = optax.scale_by_adam()


def _padded_index(degree: int, max_degree: int) -> np.ndarray:
    """Positions of [x1..xd, y1..yd] inside the padded [x1..xD, y1..yD] layout."""
    k = np.arange(degree)
    return np.concatenate([k, max_degree + k])


def _masked_chol(lvec, mask):
    """Padded Cholesky factor with the rows/columns of unused orders zeroed.

    A zero row of L gives a zero row/column of A_tau: the padded coefficient is exactly 0, and the
    Woodbury core (I + Lk^T G Lk) stays the identity there, so one padded shape serves every degree.
    """
    L = _unpack_chol(lvec, mask.shape[0])
    return L * mask[:, None] * mask[None, :]


def _loss_per_degree(p, masks, batch, family: str, horizon: float):
    """(D,) mean NLL per window for each degree's parameters (vmapped over the leading axis)."""

    def one(lvec, noise, mask):
        nll = window_nll(
            _masked_chol(lvec, mask),
            params_to_noise({"noise": noise}, family),
            family,
            horizon,
            *batch,
        )
        return jnp.mean(nll)

    return jax.vmap(one)(p["L"], p["noise"], masks)


# jit: the optimisation loop is an entry point (hundreds of steps over batched factorisations);
# module level so that repeated fits of the same family kind / horizon / batch shape reuse it.
@functools.partial(jax.jit, static_argnames=("family", "horizon"))
def _adam_step(p, state, masks, batch, lr, family: str, horizon: float):
    def total(q):
        losses = _loss_per_degree(q, masks, batch, family, horizon)
        # Degrees have disjoint parameters, so the sum's gradient is each degree's own gradient.
        return jnp.sum(losses), losses

    (_, losses), g = jax.value_and_grad(total, has_aux=True)(p)
    upd, state = _ADAM.update(g, state, p)
    return jax.tree_util.tree_map(lambda x, u: x - lr * u, p, upd), state, losses


@functools.partial(jax.jit, static_argnames=("family", "horizon"))
def _full_loss(p, masks, data, family: str, horizon: float):
    return _loss_per_degree(p, masks, data, family, horizon)


def fit_priors(
    windows: Windows,
    family: str,
    horizon: float,
    degrees: Sequence[int],
    settings: FitSettings = FitSettings(),
    on_step: Callable[[], None] | None = None,
) -> list[dict]:
    """Maximise the marginal likelihood of ``windows`` over A and the noise parameters, for every
    degree at once (independent parameters, one compiled step; see ``_masked_chol``).

    Args:
      windows: windows of one family and horizon.
      family: one of ``FAMILIES``.
      horizon: window length in seconds.
      degrees: polynomial degrees to fit.
      on_step: called after every optimisation step (progress).

    Returns:
      One dict per degree: {"degree", "A": (2d, 2d) list in seconds, "B": JSON noise dict,
      "loss": mean NLL per window at the best evaluated step, "best_step", "num_params"}.
    """
    if family not in FAMILIES:
        raise ValueError(f"unknown prior family {family!r}; expected one of {FAMILIES}")
    if windows.num_windows == 0:
        raise ValueError(f"no {family} windows of {horizon} s to fit")
    degrees = [int(d) for d in degrees]
    dmax = max(degrees)
    m = 2 * dmax
    tril = np.tril_indices(m)
    with jax.enable_x64(True):
        lvecs, noises, masks = [], [], []
        for d in degrees:
            p0 = _initial_params(windows, family, d, horizon)
            idx = _padded_index(d, dmax)
            L_sub = np.zeros((2 * d, 2 * d))
            L_sub[np.tril_indices(2 * d)] = np.asarray(p0["L"])
            L = np.zeros((m, m))
            L[np.ix_(idx, idx)] = L_sub  # log-diagonal of unused orders stays 0 (masked anyway)
            lvecs.append(L[tril])
            noises.append(np.asarray(p0["noise"]))
            mask = np.zeros(m)
            mask[idx] = 1.0
            masks.append(mask)
        params = {"L": jnp.asarray(np.stack(lvecs)), "noise": jnp.asarray(np.stack(noises))}
        masks = jnp.asarray(np.stack(masks))
        schedule = optax.cosine_decay_schedule(
            settings.learning_rate,
            settings.steps,
            alpha=settings.final_learning_rate / settings.learning_rate,
        )
        data = tuple(jnp.asarray(x) for x in _arrays(windows))
        W = windows.num_windows
        bs = min(settings.batch_size, W)
        state = _ADAM.init(params)
        rng = np.random.default_rng(settings.seed)
        nd = len(degrees)
        best_loss = np.full(nd, np.inf)
        best_step = np.zeros(nd, np.int64)
        best_params = {k: np.array(v) for k, v in params.items()}

        def record(losses, it, p):
            losses = np.asarray(losses)
            better = np.isfinite(losses) & (losses < best_loss)
            if better.any():
                best_loss[better] = losses[better]
                best_step[better] = it
                for k in ("L", "noise"):
                    best_params[k][better] = np.asarray(p[k])[better]

        eval_every = max(1, settings.steps // 20)
        for it in range(settings.steps + 1):
            if bs < W:
                if it % eval_every == 0 or it == settings.steps:
                    record(_full_loss(params, masks, data, family, horizon), it, params)
                if it == settings.steps:
                    break
                sel = jnp.asarray(rng.choice(W, size=bs, replace=False))
                batch = tuple(x[sel] for x in data)
            else:
                batch = data
            new_params, state, losses = _adam_step(
                params, state, masks, batch, jnp.asarray(schedule(it)), family, horizon
            )
            if bs >= W:  # full batch: the step's losses are the full losses before the update
                record(losses, it, params)
            if on_step is not None:
                on_step()
            if it == settings.steps:
                break
            params = new_params
        out = []
        for k, d in enumerate(degrees):
            idx = _padded_index(d, dmax)
            L = np.asarray(_masked_chol(jnp.asarray(best_params["L"][k]), masks[k]))
            s_vec = _scale_vector(d, horizon)
            A = (L @ L.T)[np.ix_(idx, idx)] * s_vec[:, None] * s_vec[None, :]
            B = {
                key: np.asarray(v)
                for key, v in params_to_noise(
                    {"noise": jnp.asarray(best_params["noise"][k])}, family
                ).items()
            }
            out.append(
                {
                    "degree": d,
                    "A": (0.5 * (A + A.T)).tolist(),
                    "B": _b_json(B, family),
                    "loss": float(best_loss[k]),
                    "best_step": int(best_step[k]),
                    "num_params": num_params(d, family),
                }
            )
    return out


def fit_prior(
    windows: Windows,
    family: str,
    degree: int,
    horizon: float,
    settings: FitSettings = FitSettings(),
) -> dict:
    """``fit_priors`` for a single degree."""
    return fit_priors(windows, family, horizon, [degree], settings)[0]


def _b_json(B: dict, family: str) -> dict:
    """Noise parameters in the published layout (B_d as a 3 x 1 column, scalars as 1-lists)."""
    if family == "ego":
        return {"B_diag": [float(B["B_diag"])], "B_by_diag": [float(B["B_by_diag"])]}
    return {
        "B_d": [[float(v)] for v in np.ravel(B["B_d"])],
        "B_theta": [float(B["B_theta"])],
        "B_const": [float(B["B_const"])],
    }


def estimate_family(
    windows: Windows,
    family: str,
    horizon: float,
    degrees: Iterable[int] = range(1, 9),
    settings: FitSettings = FitSettings(),
    dataset: str = "",
    on_step: Callable[[], None] | None = None,
) -> dict:
    """Fit every degree and assemble the JSON document of one ``<family>_<k>s.json``.

    ``degrees`` must be 1..D: the files are read by index (entry degree - 1).
    """
    degrees = [int(d) for d in degrees]
    if degrees != list(range(1, len(degrees) + 1)):
        raise ValueError(
            f"degrees must be 1..D without gaps (the files are indexed by degree - 1), "
            f"got {degrees}"
        )
    n = windows.num_samples
    fits = fit_priors(windows, family, horizon, degrees, settings, on_step)
    losses = [f["loss"] for f in fits]
    aic = [f["loss"] + f["num_params"] for f in fits]
    bic = [f["loss"] + f["num_params"] * math.log(n) / 2.0 for f in fits]
    ia, ib = int(np.argmin(aic)), int(np.argmin(bic))
    return {
        "degree": degrees,
        "losses": losses,
        "A_list": [f["A"] for f in fits],
        "B_list": [f["B"] for f in fits],
        "bic_scores": bic,
        "best_bic": bic[ib],
        "best_bic_A": fits[ib]["A"],
        "best_bic_B": fits[ib]["B"],
        "best_bic_deg": degrees[ib],
        "best_bic_deg_idx": ib,
        "aic_scores": aic,
        "best_aic": aic[ia],
        "best_aic_A": fits[ia]["A"],
        "best_aic_B": fits[ia]["B"],
        "best_aic_deg": degrees[ia],
        "best_aic_deg_idx": ia,
        "lr": {
            "schedule": "cosine",
            "init": settings.learning_rate,
            "final": settings.final_learning_rate,
        },
        "optimizer": "optax.adam",
        "epochs": settings.steps,
        "best_epochs": [f["best_step"] for f in fits],
        "batch_size": settings.batch_size,
        "num_windows": windows.num_windows,
        "num_tracks": windows.num_tracks,
        "dataset": dataset,
        "estimator": "data_prep.priors_estimate (marginal likelihood, start-point noise included)",
    }


def write_prior_file(doc: dict, out_dir: pathlib.Path, family: str, horizon_s: int) -> pathlib.Path:
    """Write ``<out_dir>/<family>/<family>_<k>s.json``."""
    from epd_jax import outputs

    path = pathlib.Path(out_dir) / family / f"{family}_{int(horizon_s)}s.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    outputs.write_text(path, json.dumps(doc))  # temporary name, then rename
    return path


# ---------------------------------------------------------------- dataset driver / CLI


def _scenario_folders(raw: pathlib.Path) -> list[pathlib.Path]:
    """Every folder under ``raw`` that holds a ``scenario_*.parquet`` (A2 scenario layout), sorted."""
    folders = sorted({p.parent for p in raw.rglob("scenario_*.parquet")})
    if not folders:
        raise RawDataError(f"{raw}: no scenario folders (scenario_*.parquet) found")
    return folders


def _describe(e: BaseException) -> str:
    return f"{type(e).__name__}: {e}"  # the shard writer's skip-reason format


def estimate_dataset(
    raw: pathlib.Path,
    out: pathlib.Path,
    dataset_name: str = "",
    max_scenarios: int | None = None,
    horizons: Sequence[int] = (5, 6),
    degrees: Iterable[int] = range(1, 9),
    settings: FitSettings = FitSettings(),
    stride_steps: int = 10,
    progress: bool = True,
    strict: bool = False,
    skipped: list | None = None,
) -> list[pathlib.Path]:
    """Read A2-format scenario folders, cut windows, fit every family/horizon, write the JSONs.

    A scenario that cannot be read (any error of one folder but ``MemoryError``) is skipped, as
    ``python -m data_prep av2`` does: a line naming the folder and the problem goes to stderr and
    ``{"folder" (relative to ``raw``), "scenario_id", "reason"}`` is appended to ``skipped``; every
    JSON written records ``num_scenes`` (used) and ``num_skipped_scenes`` / ``skipped_scenes``.
    The run is refused only when no scenario at all could be read.

    Raises:
      RawDataError: no scenario folders, no readable scenario at all, or (``strict``) the first
        unreadable one.
    """
    import sys

    from data_prep.readers.argoverse2 import read_scenario_folder

    raw = pathlib.Path(raw)
    folders = _scenario_folders(raw)[:max_scenarios]
    skipped = skipped if skipped is not None else []
    per = {h: {} for h in horizons}
    it = folders
    bar = None
    if progress:
        from tqdm import tqdm

        it = bar = tqdm(folders, desc="priors: reading scenarios", file=sys.stderr)
    used = 0
    for folder in it:
        try:
            scene = read_scenario_folder(folder)
            windows = {h: scene_windows(scene, h, stride_steps) for h in horizons}
        except MemoryError:
            raise  # a property of the machine, not of the scenario
        except Exception as e:  # noqa: BLE001 - any failure of one scenario is recorded
            if strict:
                raise RawDataError(f"{folder}: {_describe(e)} (--strict)") from None
            rel = str(folder.relative_to(raw)) if folder.is_relative_to(raw) else str(folder)
            skipped.append({"folder": rel, "scenario_id": folder.name, "reason": _describe(e)})
            line = f"priors: skipped {folder}: {_describe(e)}"
            if bar is not None:
                bar.write(line, file=sys.stderr)
            else:
                print(line, file=sys.stderr)
            continue
        used += 1
        for h in horizons:
            for fam, w in windows[h].items():
                per[h].setdefault(fam, []).append(w)
    if used == 0:
        raise RawDataError(
            f"{raw}: none of the {len(folders)} scenario folder(s) could be read "
            f"(first: {skipped[0]['reason'] if skipped else '?'})"
        )
    written = []
    degrees = list(degrees)
    jobs = [(h, fam) for h in horizons for fam in FAMILIES if fam in per[h]]
    fit_bar = None
    if progress and jobs:  # the fits are most of the time: one bar over every Adam step
        from tqdm import tqdm

        fit_bar = tqdm(
            total=len(jobs) * (settings.steps + 1), desc="priors: fitting", file=sys.stderr
        )
    for h in horizons:
        for fam in FAMILIES:
            if fam not in per[h]:
                print(f"priors: no {fam} windows of {h} s in {raw}; {fam}_{h}s.json not written")
                continue
            w = Windows.concatenate(per[h][fam])
            if fit_bar is not None:
                fit_bar.set_postfix_str(f"{fam} {h} s")
            else:
                print(
                    f"priors: fitting {fam} {h} s ({w.num_windows} windows, degrees "
                    f"{degrees[0]}-{degrees[-1]}, {settings.steps} Adam steps)",
                    flush=True,
                )
            doc = estimate_family(
                w,
                fam,
                float(h),
                degrees,
                settings,
                dataset_name,
                on_step=fit_bar.update if fit_bar is not None else None,
            )
            doc["num_scenes"] = used
            doc["num_skipped_scenes"] = len(skipped)
            doc["skipped_scenes"] = list(skipped)
            written.append(write_prior_file(doc, out, fam, h))
            line = f"priors: {written[-1]} ({w.num_windows} windows, {w.num_tracks} tracks)"
            if fit_bar is not None:
                fit_bar.write(line, file=sys.stdout)
            else:
                print(line)
    if fit_bar is not None:
        fit_bar.close()
    print(f"priors: {used} scenes used, {len(skipped)} skipped (listed in the JSON files)")
    return written

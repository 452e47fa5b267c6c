"""Tests of prior loading, validation and derived matrices (data_prep.priors, reference-notes §2.2-2.3)."""

from __future__ import annotations

import hashlib
import json
import shutil

import numpy as np
import pytest
from conftest import shared_path

from data_prep import priors as P
from epd_jax import polynomials


@pytest.fixture(scope="module")
def priors_dir():
    return shared_path("data", "priors")


@pytest.fixture(scope="module")
def a2(priors_dir):
    return P.load_priors(priors_dir, "argoverse2")


def _json(priors_dir, family, seconds, dataset="argoverse2"):
    return json.loads((priors_dir / dataset / family / f"{family}_{seconds}s.json").read_text())


def test_family_mapping():
    expect = [
        "vehicle",
        "pedestrian",
        "cyclist",
        "cyclist",
        "vehicle",
        "vehicle",
        "vehicle",
        "vehicle",
        "cyclist",
        "vehicle",
    ]
    assert [P.family_of(t, False) for t in range(10)] == expect
    assert all(P.family_of(t, True) == "ego" for t in range(10))
    np.testing.assert_array_equal(
        P.families_of(np.array([0, 1, 3, 9, 0]), 4),
        ["vehicle", "pedestrian", "cyclist", "vehicle", "ego"],
    )
    with pytest.raises(ValueError, match="av_index 5 out of range"):
        P.families_of(np.array([0, 1]), 5)


def test_interleave_hand_case():
    a = np.array(
        [[4.0, 1.0, 0.5, 0.2], [1.0, 3.0, 0.3, 0.1], [0.5, 0.3, 2.0, 0.7], [0.2, 0.1, 0.7, 1.0]]
    )  # [x1, x2, y1, y2]
    got = P.interleave_coefficients(a, 1e8)  # [c0x, c0y, x1, y1, x2, y2]
    expect = np.array(
        [
            [1e8, 0, 0, 0, 0, 0],
            [0, 1e8, 0, 0, 0, 0],
            [0, 0, 4.0, 0.5, 1.0, 0.2],
            [0, 0, 0.5, 2.0, 0.3, 0.7],
            [0, 0, 1.0, 0.3, 3.0, 0.1],
            [0, 0, 0.2, 0.7, 0.1, 1.0],
        ]
    )
    np.testing.assert_array_equal(got, expect)


def test_reverse_cp_order():
    cov = np.arange(36.0).reshape(6, 6)  # 3 cps
    idx = [4, 5, 2, 3, 0, 1]
    np.testing.assert_array_equal(P.reverse_cp_order(cov), cov[np.ix_(idx, idx)])


def test_history_prior_is_the_monomial_prior_in_seconds_before_present(a2, priors_dir):
    """Curve covariances agree: Bernstein (reversed) at tau <-> monomial at s = 4.9 (1 - tau)."""
    a_list = np.array(_json(priors_dir, "vehicle", 5)["A_list"][4])
    mono = P.interleave_coefficients(a_list, 1e-3)
    hist = a2["vehicle"].hist_cov
    assert hist.shape == (12, 12)
    np.testing.assert_allclose(hist, hist.T, atol=1e-9)
    taus = np.array([0.0, 0.3, 0.77, 1.0])
    b = polynomials.kron_i2(polynomials.basis(5, taus))
    m = polynomials.kron_i2(polynomials.monomial_row(4.9 * (1.0 - taus), 5))
    np.testing.assert_allclose(b @ hist @ b.T, m @ mono @ m.T, rtol=1e-9, atol=1e-9)
    # The present (tau = 1) carries only the 1e-3 intercept.
    np.testing.assert_allclose(b[-2:] @ hist @ b[-2:].T, 1e-3 * np.eye(2), atol=1e-12)


def test_future_prior_and_noise_read_from_files(a2, priors_dir):
    for fam in P.FAMILIES:
        doc6, doc5 = _json(priors_dir, fam, 6), _json(priors_dir, fam, 5)
        a6 = np.array(doc6["A_list"][5])
        fut = a2[fam].fut_cov
        assert fut.shape == (14, 14)
        np.testing.assert_array_equal(fut[:2, :2], 1e8 * np.eye(2))
        assert not fut[:2, 2:].any()
        np.testing.assert_array_equal(fut[2::2, 2::2], a6[:6, :6])  # x-x block
        np.testing.assert_array_equal(fut[3::2, 3::2], a6[6:, 6:])  # y-y block
        np.testing.assert_array_equal(fut[2::2, 3::2], a6[:6, 6:])  # x-y block
        np.testing.assert_allclose(a2[fam].fut_precision @ fut, np.eye(14), atol=1e-4)  # cond ~1e9
        for noise, doc, deg in ((a2[fam].hist_noise, doc5, 5), (a2[fam].fut_noise, doc6, 6)):
            b = doc["B_list"][deg - 1]
            if fam == "ego":
                assert noise.kind == "ego"
                np.testing.assert_array_equal(
                    noise.ego_cov,
                    [[b["B_diag"][0], b["B_by_diag"][0]], [b["B_by_diag"][0], b["B_diag"][0]]],
                )
            else:
                assert noise.kind == "polar"
                np.testing.assert_array_equal(noise.range_coeffs, np.ravel(b["B_d"]))
                assert noise.bearing_var == b["B_theta"][0] and noise.const_var == b["B_const"][0]


def test_identity(a2, priors_dir):
    assert len(a2.file_sha256) == 8
    for rel, sha in a2.file_sha256.items():
        assert hashlib.sha256((priors_dir / rel).read_bytes()).hexdigest() == sha
    ident = a2.identity()
    assert json.loads(json.dumps(ident)) == ident
    assert P.load_priors(priors_dir, "argoverse2").sha256 == a2.sha256
    assert P.load_priors(priors_dir, "waymo").sha256 != a2.sha256


@pytest.fixture
def tmp_priors(tmp_path, priors_dir):
    """A writable copy of the 8 argoverse2 files used."""
    for fam in P.FAMILIES:
        (tmp_path / "argoverse2" / fam).mkdir(parents=True)
        for k in (5, 6):
            name = f"{fam}_{k}s.json"
            shutil.copy(
                priors_dir / "argoverse2" / fam / name, tmp_path / "argoverse2" / fam / name
            )
    return tmp_path


def _edit(path, fn):
    doc = json.loads(path.read_text())
    fn(doc)
    path.write_text(json.dumps(doc))


def _set_a(doc, value):
    doc["A_list"][5] = value


def _non_pd(doc):
    a = np.array(doc["A_list"][5])
    a[0, 0] = -1.0
    doc["A_list"][5] = a.tolist()


CORRUPTIONS = {
    "missing": (lambda p: p.unlink(), "missing"),
    "json": (lambda p: p.write_text("{not json"), "not valid JSON"),
    "no_A_list": (lambda p: _edit(p, lambda d: d.pop("A_list")), "key 'A_list' missing"),
    "short": (lambda p: _edit(p, lambda d: d.update(A_list=d["A_list"][:3])), ">= 6 entries"),
    "shape": (
        lambda p: _edit(p, lambda d: _set_a(d, [[1.0, 0.0], [0.0, 1.0]])),
        r"expected \(12, 12\)",
    ),
    "non_pd": (lambda p: _edit(p, _non_pd), "not positive definite"),
    "nan": (
        lambda p: p.write_text(p.read_text().replace('"B_theta": [', '"B_theta": [NaN, ')),
        "B_theta",
    ),
    "no_B_theta": (
        lambda p: _edit(p, lambda d: d["B_list"][5].pop("B_theta")),
        r"lacks \['B_theta'\]",
    ),
}


@pytest.mark.parametrize("kind", sorted(CORRUPTIONS))
def test_bad_file_names_the_file(tmp_priors, kind):
    corrupt, problem = CORRUPTIONS[kind]
    path = tmp_priors / "argoverse2" / "vehicle" / "vehicle_6s.json"
    corrupt(path)
    with pytest.raises(P.PriorsError, match=problem) as info:
        P.load_priors(tmp_priors, "argoverse2")
    msg = str(info.value)
    assert str(path) in msg
    assert "python -m data_prep priors --raw RAW_DIR --out <priors_dir>/<dataset>" in msg


def test_ego_file_needs_ego_keys(tmp_priors):
    path = tmp_priors / "argoverse2" / "ego" / "ego_5s.json"
    _edit(path, lambda d: d["B_list"][4].pop("B_by_diag"))
    with pytest.raises(P.PriorsError, match=r"ego_5s.json.*lacks \['B_by_diag'\]"):
        P.load_priors(tmp_priors, "argoverse2")


def test_missing_dataset_folder(tmp_path):
    with pytest.raises(P.PriorsError, match=f"{tmp_path / 'argoverse2'} does not exist"):
        P.load_priors(tmp_path, "argoverse2")


def test_changed_file_changes_identity(tmp_priors, a2):
    path = tmp_priors / "argoverse2" / "cyclist" / "cyclist_5s.json"
    path.write_text(path.read_text() + "\n")
    other = P.load_priors(tmp_priors, "argoverse2")
    assert other.sha256 != a2.sha256
    np.testing.assert_array_equal(other["cyclist"].hist_cov, a2["cyclist"].hist_cov)

"""experiments.tools.bench_guidance: the guided-vs-unguided sampling benchmark runs end to end on
the parity scene and writes its three variants with positive times.

The real samplers take about a minute to compile three times on a small CPU (the full mode
differentiates the denoiser), so ``sampler.make_sample_fn`` is replaced here by a stand-in with
the same call signature and output keys; what is checked is the tool: the scene and guide inputs
it builds, the three compiled variants (unguided without ``guide``, x0 / full with it), the
alternated timing, the summary and its JSON. The real samplers are what ``tests/test_guidance.py``
checks."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
from conftest import shared_path

from epd_jax import guidance, sampler
from experiments.tools import bench_guidance


def _stand_in(calls: list):
    def make_sample_fn(graphdef, cfg, num_samples, ddim_steps, *, jit=True, guidance=None, **kw):
        calls.append((num_samples, ddim_steps, guidance))
        shift = {None: 0.0, "x0": 0.5, "full": 1.0}[None if guidance is None else guidance.mode]

        def sample(variables, fields, key, x_T=None, guide=None):
            assert (guide is None) == (guidance is None)
            b, a = fields["agent_valid"].shape
            pos = fields["agent_x"][:, :, -1, :2]  # (B, A, 2) current positions, scene frame
            shape = (b, num_samples, a, cfg.model.fut_steps, 2)
            traj = jnp.broadcast_to(pos[:, None, :, None, :], shape) + shift
            return {
                "traj_scene": traj,
                "heading_scene": jnp.zeros(shape[:-1]),
                "vel_scene": jnp.zeros(shape),
                "x0": jnp.full((b, num_samples, a, cfg.model.x_dim), shift),
            }

        return jax.jit(sample) if jit else sample

    return make_sample_fn


def test_bench_guidance_writes_three_timed_variants(tmp_path, monkeypatch, capsys):
    parity = shared_path("data", "parity")
    calls = []
    monkeypatch.setattr(sampler, "make_sample_fn", _stand_in(calls))
    out = tmp_path / "bench.json"
    argv = ["--config", "smoke", "--parity", str(parity), "--samples", "2", "--ddim-steps", "2"]
    argv += ["--rounds", "2", "--max-agents", "8", "--max-map", "16", "--out", str(out)]
    assert bench_guidance.main(argv) == 0
    summary = json.loads(out.read_text())
    variants = summary["variants"]
    assert sorted(variants) == ["full", "unguided", "x0"]
    for name, v in variants.items():
        assert len(v["runs_s"]) == 2 and all(t > 0 for t in v["runs_s"]), name
        assert 0 < v["min_s"] <= v["median_s"] <= v["max_s"]
        assert v["compile_s"] > 0
    for name in ("x0", "full"):
        r = variants[name]
        np.testing.assert_allclose(
            r["ratio_to_unguided"], r["median_s"] / variants["unguided"]["median_s"]
        )
        assert r["target_ratio"] == bench_guidance.TARGETS[name]
        assert isinstance(r["meets_target"], bool)
    np.testing.assert_allclose(variants["x0"]["max_x0_change_m"], 0.5)  # the stand-in's shift
    # the samplers asked for: S and K as given; unguided, then both modes on the same costs
    assert [(s, k) for s, k, _ in calls] == [(2, 2)] * 3
    assert calls[0][2] is None
    assert [g.mode for _, _, g in calls[1:]] == ["x0", "full"]
    assert all(isinstance(g, guidance.GuidanceConfig) for _, _, g in calls[1:])
    assert all(g.costs == ("collision", "offroad") for _, _, g in calls[1:])
    run = summary["run"]
    assert (run["samples"], run["ddim_steps"], run["rounds"]) == (2, 2, 2)
    assert run["num_agents"] == 8 and run["road_edge_segments"] == 0  # S1: no map_features
    assert summary["machine"]["cpu_count"] > 0 and summary["machine"]["jax"] == jax.__version__
    text = capsys.readouterr().out
    assert "| x0 |" in text and "| full |" in text and "median / unguided" in text
    assert "offroad cost compiles to a constant 0" in text
    assert run["padded_segments"] == 0  # no road edge: no segment padded in


def test_parity_scene_has_the_guidance_fields():
    parity = shared_path("data", "parity")
    rec = bench_guidance.parity_scene("S1", parity, max_agents=6)
    assert len(rec["agent_ids"]) == 6 and rec["scenario_id"] == "parity_S1"
    assert int(rec["focal_index"]) == 0 and int(rec["av_index"]) == 1
    assert guidance.agent_row(rec, "focal") == 0 and guidance.agent_row(rec, "av") == 1


def test_help_does_not_import_jax():
    import subprocess
    import sys

    from conftest import REPO

    code = (
        "import sys\nfrom experiments.tools import bench_guidance\n"
        "try:\n    bench_guidance.main(['--help'])\nexcept SystemExit as e:\n    print('exit', e.code)\n"
        "print('jax imported:', 'jax' in sys.modules)\n"
    )
    r = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60
    )
    assert "exit 0" in r.stdout and "jax imported: False" in r.stdout, r.stdout + r.stderr

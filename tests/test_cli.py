"""What every command shares (``epd_jax.cli``, ``epd_jax.runtime``): arguments are parsed before
JAX is imported, the persistent compilation cache is on by default in the user's cache folder
(and off with the switch), and Orbax's / XLA's noise is filtered unless ``--debug``."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
from conftest import REPO

COMMANDS = (
    "experiments.train",
    "experiments.eval",
    "experiments.sample",
    "experiments.sweep",
    "experiments.ablate",
    "experiments.demo",
    "experiments.score_rollouts",
    "experiments.import_torch",
    "experiments.tools.diagnose",
    "experiments.tools.offroad_onsets",
    "experiments.tools.edge_density",
    "experiments.tools.diffusion_unit",
    "data_prep",
    "data_prep av2",
    "data_prep priors",
    "data_prep waymo",
    "data_prep sumo",
    "data_prep av2-sensor",
)


def _python(code: str, env: dict | None = None, **kw) -> subprocess.CompletedProcess:
    full = {**os.environ, "PYTHONPATH": str(REPO), **(env or {})}
    for k in [k for k, v in full.items() if v is None]:
        del full[k]
    return subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, env=full, capture_output=True, text=True, **kw
    )


@pytest.mark.parametrize("command", COMMANDS)
def test_help_and_usage_errors_do_not_import_jax(command):
    module, *sub = command.split()
    code = (
        "import runpy, sys\n"
        "for argv in (['--help'], ['--no-such-flag']):\n"
        f"    sys.argv = ['prog', *{sub!r}, *argv]\n"
        "    try:\n"
        f"        runpy.run_module({module!r}, run_name='__main__')\n"
        "    except SystemExit as e:\n"
        "        print('exit', e.code)\n"
        "print('jax imported:', 'jax' in sys.modules)\n"
    )
    r = _python(code, timeout=60)
    assert "exit 0" in r.stdout and "exit 2" in r.stdout, r.stdout + r.stderr
    assert "jax imported: False" in r.stdout


COMPILE = (
    "import sys\n"
    "from epd_jax import cli\n"
    "import argparse\n"
    "args = cli.add_common_args(argparse.ArgumentParser()).parse_args(sys.argv[1:])\n"
    "cli.setup(args)\n"
    "import jax, jax.numpy as jnp\n"
    "print(float(jax.jit(lambda x: jnp.tanh(x @ x.T).sum())(jnp.ones((8, 8)))))\n"
)


def _entries(folder):
    return [p for p in folder.rglob("*") if p.is_file()] if folder.exists() else []


def test_compilation_cache_is_on_by_default_in_the_user_cache_folder(tmp_path):
    base = {
        "JAX_COMPILATION_CACHE_DIR": None,  # the suite's own session cache, not the user's
        "EPD_JAX_CACHE_DIR": None,
        "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",  # cache even this tiny program
        "XDG_CACHE_HOME": str(tmp_path / "xdg"),
    }
    default = tmp_path / "xdg" / "epd-jax" / "xla"
    r = _python(COMPILE, base, timeout=120)
    assert r.returncode == 0, r.stderr
    assert _entries(default), "nothing cached in the default folder"

    own = tmp_path / "own"
    assert _python(COMPILE, {**base, "EPD_JAX_CACHE_DIR": str(own)}).returncode == 0
    assert _entries(own)

    for env, argv in (({"EPD_JAX_COMPILE_CACHE": "0"}, ""), ({}, " --no-compile-cache")):
        off = tmp_path / f"off{len(argv)}"
        code = COMPILE.replace("sys.argv[1:]", repr(argv.split()))
        r = _python(code, {**base, "EPD_JAX_CACHE_DIR": str(off), **env}, timeout=120)
        assert r.returncode == 0, r.stderr
        assert not _entries(off), f"cached although switched off ({env or argv})"


FILTER = (
    "import sys, logging\n"
    "from epd_jax import runtime\n"
    "runtime.configure(compile_cache=False, quiet=sys.argv[1] == 'quiet')\n"
    "import os\n"
    "print('cpp level', os.environ.get('TF_CPP_MIN_LOG_LEVEL'))\n"
    "from absl import logging as absl_logging\n"
    "absl_logging.warning('Attempted to create temporary directory /w/3.orbax-checkpoint-tmp-1 "
    "which already exists. Removing existing directory since it is not finalized.')\n"
    "absl_logging.warning('a warning a user needs')\n"
)


def test_orbax_and_xla_noise_is_filtered_unless_debug():
    env = {"TF_CPP_MIN_LOG_LEVEL": None}
    quiet = _python(FILTER.replace("sys.argv[1]", "'quiet'"), env, timeout=60)
    assert quiet.returncode == 0, quiet.stderr
    assert "cpp level 3" in quiet.stdout
    assert "not finalized" not in quiet.stderr and "a warning a user needs" in quiet.stderr
    loud = _python(FILTER.replace("sys.argv[1]", "'debug'"), env, timeout=60)
    assert "cpp level 3" not in loud.stdout
    assert "not finalized" in loud.stderr and "a warning a user needs" in loud.stderr


def test_eval_takes_quiet_like_sweep_and_ablate():
    """``experiments.eval --quiet`` is ``--no-progress`` (sweep and ablate spell it --quiet)."""
    from experiments import eval as ev

    ap = ev.build_parser()
    assert ap.parse_args(["--checkpoint", "m", "--shards", "s", "--quiet"]).no_progress
    assert ap.parse_args(["--checkpoint", "m", "--shards", "s", "--no-progress"]).no_progress
    assert not ap.parse_args(["--checkpoint", "m", "--shards", "s"]).no_progress

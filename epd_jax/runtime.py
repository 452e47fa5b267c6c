"""Process setup before the first compile: the persistent compilation cache and the log filter.

Every command calls ``configure`` right after parsing its arguments (``epd_jax.cli.setup``); a
library user may call it once at the top of a script or notebook.

* **Persistent compilation cache, on by default.** XLA compiles dominate short runs on CPU (a
  20-step smoke training run: 287 s without, 57 s with a warm cache, issue #16), and every command
  compiles the same few functions for the same shapes. Compiled programs are kept in
  ``$EPD_JAX_CACHE_DIR`` if set, else ``$XDG_CACHE_HOME/epd-jax/xla`` (``~/.cache/epd-jax/xla``).
  JAX keys each entry by the program, the JAX/jaxlib version, the backend and the compile options,
  so a stale entry is never used for a different program. Off: ``--no-compile-cache`` on any
  command, or ``EPD_JAX_COMPILE_CACHE=0``. A ``JAX_COMPILATION_CACHE_DIR`` set by the user wins.
  The cache is trusted code (JAX's warning): keep it in a folder only you can write.
* **Log filter, on unless ``--debug``.** Orbax's warning that it removes the temporary folder of
  an interrupted checkpoint write (the loop says what it resumes from instead) and the read-only
  manager notices are dropped; XLA's C++ log is limited to fatal messages
  (``TF_CPP_MIN_LOG_LEVEL=3``, which silences the "Very slow compile?" banners: XLA has no switch
  for those alone; real failures still arrive as Python exceptions). A ``TF_CPP_MIN_LOG_LEVEL`` set
  by the user wins. It must be set before JAX is imported, which is why commands parse first.
"""

from __future__ import annotations

import logging
import os
import pathlib
import sys

CACHE_DIR_ENV = "EPD_JAX_CACHE_DIR"
CACHE_SWITCH_ENV = "EPD_JAX_COMPILE_CACHE"  # "0" / "off" / "false": no persistent cache
# Compiles faster than this are not worth a disk entry (JAX's default is 1 s; the CPU programs
# here that take 0.3-1 s add up to most of a short command's start-up).
MIN_COMPILE_S = 0.3

# Orbax / absl messages that tell a user nothing they can act on (substrings).
_DROPPED = (
    "Removing existing directory since it is not finalized",
    "CheckpointManagerOptions.read_only=True",
)


def default_cache_dir() -> pathlib.Path:
    """``$EPD_JAX_CACHE_DIR``, else ``$XDG_CACHE_HOME/epd-jax/xla``, else ``~/.cache/epd-jax/xla``."""
    if os.environ.get(CACHE_DIR_ENV):
        return pathlib.Path(os.environ[CACHE_DIR_ENV]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or pathlib.Path.home() / ".cache"
    return pathlib.Path(base) / "epd-jax" / "xla"


def cache_enabled_by_env() -> bool:
    return os.environ.get(CACHE_SWITCH_ENV, "1").strip().lower() not in ("0", "off", "false", "no")


class _DropNoise(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        try:
            msg = record.getMessage()
        except Exception:  # a malformed record is not ours to judge
            return True
        return not any(s in msg for s in _DROPPED)


_FILTER = _DropNoise()


def configure(
    *, compile_cache: bool = True, cache_dir: str | os.PathLike | None = None, quiet: bool = True
) -> pathlib.Path | None:
    """Sets up the compilation cache and the log filter; returns the cache folder (None: off).

    Call before the first compile. ``quiet=False`` (``--debug``) keeps every log line.
    """
    if quiet:
        if "jax" not in sys.modules:  # read once, when jaxlib loads
            os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
        for name in ("absl", "orbax", ""):
            logger = logging.getLogger(name)
            if _FILTER not in logger.filters:
                logger.addFilter(_FILTER)
    import jax

    if not compile_cache or not cache_enabled_by_env():
        jax.config.update("jax_enable_compilation_cache", False)
        return None
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        folder = pathlib.Path(os.environ["JAX_COMPILATION_CACHE_DIR"])
    else:
        folder = pathlib.Path(cache_dir) if cache_dir is not None else default_cache_dir()
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:  # an optimisation only: say so and run without it
        print(f"compilation cache off: cannot create {folder} ({e.strerror})", file=sys.stderr)
        jax.config.update("jax_enable_compilation_cache", False)
        return None
    jax.config.update("jax_enable_compilation_cache", True)
    jax.config.update("jax_compilation_cache_dir", str(folder))
    if "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS" not in os.environ:  # the user's value wins
        jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_S)
    return folder

"""Writing outputs so that none is ever half-written: a temporary name beside the target, then an
atomic rename (``os.replace``); and a writability check of an output folder before long work.

Every command's results (reports, summaries, per-scene rows, sample arrays, figures) go through
these. A crash, a full disk or an interrupt leaves either the previous file or none, never a
truncated one; the temporary file is removed on failure.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import pathlib
import tempfile
from typing import Any, Callable, Iterator


class OutputError(OSError):
    """An output location cannot be written; the message names it."""


@contextlib.contextmanager
def atomic_path(path: str | pathlib.Path) -> Iterator[pathlib.Path]:
    """Yields a temporary path beside ``path``; on success renames it onto ``path``.

    The temporary file keeps the target's suffix (writers that pick a format from it, like
    matplotlib and ``np.savez``, see the right one). A write that fails on the file system (a
    full disk, a read-only folder) raises ``OutputError`` naming ``path`` (not the temporary name)
    and the reason.
    """
    path = pathlib.Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(
            prefix=f".{path.name}.", suffix=f".tmp{path.suffix}", dir=path.parent
        )
    except OSError as e:
        raise OutputError(f"{path}: cannot write ({e.strerror or e})") from e
    os.close(fd)
    tmp = pathlib.Path(tmp)
    try:
        yield tmp
        os.replace(tmp, path)
    except OutputError:
        raise
    except OSError as e:
        raise OutputError(f"{path}: cannot write ({e.strerror or e})") from e
    finally:
        if tmp.exists():
            tmp.unlink()


def write_bytes(path: str | pathlib.Path, data: bytes) -> pathlib.Path:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return pathlib.Path(path)


def write_text(path: str | pathlib.Path, text: str) -> pathlib.Path:
    return write_bytes(path, text.encode())


def write_json(path: str | pathlib.Path, obj: Any, **kwargs) -> pathlib.Path:
    """JSON, NaN / inf written as null (they are not JSON)."""
    kwargs.setdefault("indent", 2)
    kwargs.setdefault("sort_keys", True)
    return write_text(path, json.dumps(json_clean(obj), allow_nan=False, **kwargs) + "\n")


def write_jsonl(path: str | pathlib.Path, rows) -> pathlib.Path:
    """One JSON object per line, written whole (NaN becomes null)."""
    buf = io.StringIO()
    for row in rows:
        buf.write(json.dumps(json_clean(row), sort_keys=True, allow_nan=False) + "\n")
    return write_text(path, buf.getvalue())


def write_with(path: str | pathlib.Path, writer: Callable[[pathlib.Path], Any]) -> pathlib.Path:
    """``writer(tmp_path)`` writes the file (``np.savez``, ``fig.savefig``); renamed on success."""
    with atomic_path(path) as tmp:
        writer(tmp)
    return pathlib.Path(path)


def json_clean(obj):
    """NaN / inf -> None, recursively (JSON has no such numbers)."""
    if isinstance(obj, float):
        return obj if obj == obj and obj not in (float("inf"), float("-inf")) else None
    if isinstance(obj, dict):
        return {k: json_clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_clean(v) for v in obj]
    return obj


def check_writable(folder: str | pathlib.Path) -> pathlib.Path:
    """Creates ``folder`` and checks a file can be written in it, before any long work.

    Raises:
      OutputError: naming the folder and the reason.
    """
    folder = pathlib.Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".write-check-"):
            pass
    except OSError as e:
        raise OutputError(f"{folder}: cannot write here ({e.strerror or e})") from None
    return folder

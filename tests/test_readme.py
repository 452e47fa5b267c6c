"""The README's commands, so it cannot drift from the code: every ``python -m`` command in its
``bash`` blocks parses with that command's own parser (optional ``[...]`` parts and ``# comments``
removed; placeholders are only strings to a parser), and the blocks marked ``bash fast`` run as
written (in a temporary folder) and succeed."""

from __future__ import annotations

import importlib
import os
import re
import shlex
import subprocess
import sys

import pytest
from conftest import REPO, shared_path

README = REPO / "README.md"


def bash_blocks(text: str) -> list[tuple[str, str]]:
    """(info string, body) of every fenced block whose language is bash."""
    return [
        (m.group(1).strip(), m.group(2))
        for m in re.finditer(r"^```(bash[^\n]*)\n(.*?)^```", text, re.S | re.M)
    ]


def commands(body: str) -> list[str]:
    """Shell command lines of a block: continuations joined, comments dropped."""
    joined = re.sub(r"\\\n\s*", " ", body)
    out = []
    for line in joined.splitlines():
        line = re.sub(r"(^|\s)#.*$", "", line).strip()
        if line:
            out.append(line)
    return out


def python_m(line: str) -> list[tuple[str, list[str]]]:
    """(module, argv) of each ``python -m MODULE ...`` in a command line (``&&`` chains split)."""
    found = []
    for part in line.split("&&"):
        part = re.sub(r"\[[^\[\]]*\]", " ", part)  # optional arguments (one level)
        part = re.sub(r"\[[^\[\]]*\]", " ", part)  # nested ones
        words = shlex.split(part)
        if len(words) >= 3 and words[0] in ("python", "python3") and words[1] == "-m":
            if words[2] not in ("venv", "pytest", "pip"):
                found.append((words[2], words[3:]))
    return found


def parse(module: str, argv: list[str]) -> None:
    """Parses ``argv`` as the command does (its own checks after argparse included)."""
    if module == "data_prep":
        from data_prep.__main__ import build_parser

        command = next((a for a in argv if not a.startswith("-")), None)
        build_parser(command).parse_args(argv)
        return
    mod = importlib.import_module(module)
    if hasattr(mod, "parse_args"):
        mod.parse_args(argv)
    elif hasattr(mod, "settings_from_args"):
        mod.settings_from_args(argv)
    else:
        mod.build_parser().parse_args(argv)


def all_python_commands() -> list[tuple[str, list[str]]]:
    cmds = []
    for _, body in bash_blocks(README.read_text()):
        for line in commands(body):
            cmds += python_m(line)
    return cmds


def test_the_readme_has_the_commands_it_should():
    modules = {m for m, _ in all_python_commands()}
    assert {"experiments.demo", "experiments.train", "experiments.eval", "data_prep"} <= modules
    fast = [info for info, _ in bash_blocks(README.read_text()) if info.split()[1:] == ["fast"]]
    assert fast, "no 'bash fast' block"


@pytest.mark.parametrize(
    "module,argv", all_python_commands(), ids=lambda v: v if isinstance(v, str) else " ".join(v)
)
def test_every_readme_command_parses(module, argv):
    try:
        parse(module, argv)
    except SystemExit as e:
        pytest.fail(f"README: python -m {module} {' '.join(argv)}: exit {e.code}")


def test_fast_blocks_run_as_written(tmp_path):
    """Every line of the ``bash fast`` blocks succeeds as written; the tiny demo's output is what
    it should be (tests/test_demo.py: check_tiny_output), and a rerun reuses every stage."""
    from test_demo import check_tiny_output

    from experiments import demo

    shared_path("data", "priors")  # the demo's defaults read ../shared
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    bindir = os.path.dirname(sys.executable)  # ``python`` is this interpreter
    env["PATH"] = bindir + os.pathsep + env.get("PATH", "")
    ran = []
    for info, body in bash_blocks(README.read_text()):
        if info.split()[1:] != ["fast"]:
            continue
        for line in commands(body):
            r = subprocess.run(
                ["bash", "-c", line], cwd=tmp_path, env=env, capture_output=True, text=True
            )
            assert r.returncode == 0, f"README: {line}\n{r.stdout[-2000:]}\n{r.stderr[-3000:]}"
            ran.append((line, r))
    demo_lines = [(line, r) for line, r in ran if "experiments.demo --tiny" in line]
    assert demo_lines, "the fast block no longer runs the tiny demo"
    line, first = demo_lines[0]
    out = tmp_path / shlex.split(line)[shlex.split(line).index("--out") + 1]
    check_tiny_output(out)
    again = subprocess.run(
        ["bash", "-c", line], cwd=tmp_path, env=env, capture_output=True, text=True
    )
    assert again.returncode == 0, again.stderr[-3000:]
    assert again.stdout.count("complete, skipped") == len(demo.STAGES), again.stdout

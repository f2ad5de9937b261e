"""The README's tour runs when pasted: its Python blocks, in order, at toy size (fewer draws:
the substitutions below are the only change), and every command line of its shell block is
one the CLI accepts."""

import os
import re
import shlex
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"
#: The only edits made to the pasted code: fewer draws (the tour's sizes take minutes).
TOY = {"num_samples=500": "num_samples=30", "num_warmup=200": "num_warmup=10"}


def _blocks(language: str) -> list[str]:
    return re.findall(rf"```{language}\n(.*?)```", README.read_text(encoding="utf-8"), re.S)


def test_readme_shell_commands_parse():
    from behaviorzoo.inference.workflows.cli import build_parser

    parser = build_parser()
    lines = [
        line.split("#")[0].replace("[--full]", "").strip()
        for block in _blocks("bash")
        for line in block.splitlines()
    ]
    commands = [line for line in lines if line.startswith("behaviorzoo ")]
    assert len(commands) >= 8
    for line in commands:
        argv = shlex.split(line)[1:]
        if "--help" in argv:
            continue
        parser.parse_args(argv)  # an unknown command or option exits (SystemExit)


@pytest.mark.slow
def test_readme_python_tour_runs_at_toy_size(tmp_path, monkeypatch):
    import matplotlib

    matplotlib.use("Agg")
    code = "\n".join(_blocks("python"))
    assert len(_blocks("python")) >= 2
    for full, toy in TOY.items():
        assert full in code, full
        code = code.replace(full, toy)
    monkeypatch.chdir(tmp_path)
    namespace: dict = {"__name__": "readme_tour"}
    exec(compile(code, str(README), "exec"), namespace)  # noqa: S102 - the README's own code
    for name in ("policy.png", "subgoals.png"):
        assert os.path.getsize(tmp_path / name) > 0

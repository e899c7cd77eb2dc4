"""The README's Python example runs as written."""

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_python_example_runs(tmp_path, monkeypatch):
    block = re.search(r"## Python example\n\n```python\n(.*?)```", README.read_text(), re.S)
    assert block, "the README has no Python example"
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    exec(compile(block.group(1), "README.md", "exec"), namespace)  # noqa: S102
    assert (tmp_path / "runs" / "lstm" / "evaluation.json").exists()
    # the next block ("Beliefs are torch distributions") goes on from this one
    more = re.search(r"### Beliefs are torch distributions\n.*?```python\n(.*?)```",
                     README.read_text(), re.S)
    assert more, "the README has no torch-distribution example"
    exec(compile(more.group(1), "README.md", "exec"), namespace)  # noqa: S102
    assert namespace["context"].grad is not None
    assert namespace["tracks"].count() == [0, 2]


def test_readme_commands_exist():
    from click.testing import CliRunner

    from flowbelief.cli import main

    text = README.read_text()
    for command in ("simulate", "import", "train", "evaluate", "predict", "export",
                    "reproduce"):
        assert f"flowbelief {command}" in text
        assert CliRunner().invoke(main, [command, "--help"]).exit_code == 0


def test_bring_your_own_example_runs(tmp_path, monkeypatch):
    """The "Bring your own trajectories" example: its Python block, then its commands (with
    20 training iterations instead of 500, to keep the test short)."""
    import shlex
    import subprocess

    from click.testing import CliRunner

    from flowbelief.cli import main

    section = README.read_text().split("## Bring your own trajectories", 1)[1]
    python = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    commands = re.search(r"```bash\n(.*?)```", section, re.S).group(1).strip().splitlines()
    monkeypatch.chdir(tmp_path)
    exec(compile(python, "README.md", "exec"), {})  # noqa: S102
    runner = CliRunner()
    for line in commands:
        if not line.startswith("flowbelief "):
            subprocess.run(line, shell=True, check=True, cwd=tmp_path)  # noqa: S602
            continue
        args = shlex.split(line.replace("--iterations 500", "--iterations 20"))[1:]
        result = runner.invoke(main, args)
        assert result.exit_code == 0, (line, result.output)
    assert "mean:" in result.output
    assert (tmp_path / "runs" / "cv" / "evaluation.json").exists()

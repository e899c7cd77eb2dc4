"""The README's Python example runs as written."""

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_python_example_runs(tmp_path, monkeypatch):
    block = re.search(r"## Python example\n\n```python\n(.*?)```", README.read_text(), re.S)
    assert block, "the README has no Python example"
    monkeypatch.chdir(tmp_path)
    exec(compile(block.group(1), "README.md", "exec"), {})  # noqa: S102
    assert (tmp_path / "runs" / "lstm" / "evaluation.json").exists()


def test_readme_commands_exist():
    from click.testing import CliRunner

    from flowbelief.cli import main

    text = README.read_text()
    for command in ("simulate", "train", "evaluate", "predict", "export", "reproduce"):
        assert f"flowbelief {command}" in text
        assert CliRunner().invoke(main, [command, "--help"]).exit_code == 0

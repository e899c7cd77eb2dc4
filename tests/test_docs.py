"""The README and the documentation site: their examples run as written (and print what the
README says they print), their links resolve, and the site builds with no warning."""

import re
import shlex
import subprocess
import sys
from pathlib import Path

from click.testing import CliRunner

from flowbelief.cli import main

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = ROOT / "docs"


def blocks(text: str, language: str) -> list[str]:
    return re.findall(rf"```{language}\n(.*?)```", text, re.S)


def run_commands(lines: list[str], cwd: Path) -> str:
    """Run shell lines, ``flowbelief`` ones in process (training cut to 20 iterations)."""
    runner, output = CliRunner(), ""
    for line in lines:
        if not line.startswith("flowbelief "):
            subprocess.run(line, shell=True, check=True, cwd=cwd)  # noqa: S602
            continue
        args = shlex.split(line)[1:]
        learned = args[args.index("--model") + 1] not in ("ukf", "pf", "cv-kalman") \
            if "--model" in args else True
        if args[0] == "train" and learned:
            if "--iterations" in args:
                del args[args.index("--iterations"):args.index("--iterations") + 2]
            args += ["--iterations", "20"]
        result = runner.invoke(main, args)
        assert result.exit_code == 0, (line, result.output)
        output = result.output
    return output


def test_readme_example_prints_what_it_says(tmp_path, monkeypatch, capsys):
    """The "In 30 seconds" block runs, and its output has the README's lines, numbers aside."""
    section = README.read_text().split("## In 30 seconds", 1)[1]
    code, expected = blocks(section, "python")[0], blocks(section, "text")[0]
    monkeypatch.chdir(tmp_path)
    for _ in range(2):  # re-runnable as written
        exec(compile(code, "README.md", "exec"), {})  # noqa: S102
    printed = capsys.readouterr().out.strip().splitlines()
    half = len(printed) // 2
    number = r"-?\d+(\.\d+)?"
    for got, want in zip(printed[half:], expected.strip().splitlines(), strict=True):
        pattern = re.sub(number, "NUMBER", re.escape(want)).replace("NUMBER", number)
        pattern = pattern.replace(r"\ \ ", r"\s+")
        assert re.fullmatch(pattern, got), (got, want)


def test_readme_five_lines_run(tmp_path, monkeypatch):
    """The "Your own data in five lines" commands, on the own-data page's generated file."""
    monkeypatch.chdir(tmp_path)
    own = (DOCS / "own-data.md").read_text()
    exec(compile(blocks(own, "python")[0], "own-data.md", "exec"), {})  # noqa: S102
    (tmp_path / "history.csv").write_text(
        "time,px,py\n0.0,0.1,0.0\n0.3,3.1,0.1\n0.6,6.0,0.0\n0.9,9.1,-0.1\n1.2,12.0,0.2\n")
    section = README.read_text().split("## Your own data in five lines", 1)[1]
    lines = blocks(section, "bash")[0].strip().splitlines()
    assert len(lines) == 5
    run_commands(lines, tmp_path)
    assert (tmp_path / "belief.png").stat().st_size > 0
    assert (tmp_path / "runs" / "flow" / "evaluation.json").exists()


def test_own_data_page_runs(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    own = (DOCS / "own-data.md").read_text()
    exec(compile(blocks(own, "python")[0], "own-data.md", "exec"), {})  # noqa: S102
    output = run_commands(blocks(own, "bash")[0].strip().splitlines(), tmp_path)
    assert "mean" in output
    assert (tmp_path / "runs" / "cv" / "evaluation.json").exists()


def test_tutorial_runs(tmp_path, monkeypatch):
    """Every Python block of the tutorial, in order, in one namespace."""
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    code = blocks((DOCS / "tutorial.md").read_text(), "python")
    assert len(code) >= 2
    for block in code:
        exec(compile(block, "tutorial.md", "exec"), namespace)  # noqa: S102
    assert namespace["context"].grad is not None
    assert namespace["tracks"].count() == [0, 2]


def test_trajectories_page_runs(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    for block in blocks((DOCS / "trajectories.md").read_text(), "python"):
        exec(compile(block, "trajectories.md", "exec"), namespace)  # noqa: S102
    assert tuple(namespace["paths"].shape) == (20, 12, 2)
    assert namespace["scores"]["steps"] == 12


def test_every_command_is_documented():
    readme, cli = README.read_text(), (DOCS / "cli.md").read_text()
    for command in main.commands:
        assert f"flowbelief {command}" in cli, command
        assert CliRunner().invoke(main, [command, "--help"]).exit_code == 0
    for command in ("simulate", "import", "train", "evaluate", "predict", "export",
                    "reproduce"):
        assert f"flowbelief {command}" in readme


def test_readme_is_one_or_two_screens_and_its_links_resolve():
    text = README.read_text()
    assert len(text.splitlines()) <= 250
    for target in re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", text):
        if not target.startswith("http"):
            assert (ROOT / target).exists(), target


def test_site_builds_strictly(tmp_path):
    """``mkdocs build --strict``: a broken link, anchor or API reference fails."""
    result = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-q",
                             "--site-dir", str(tmp_path / "site")], cwd=ROOT,
                            capture_output=True, text=True)
    assert result.returncode == 0, result.stderr[-3000:]
    assert (tmp_path / "site" / "api" / "index.html").exists()


def test_the_readme_installs_the_torch_the_package_asks_for():
    import tomllib

    pin = re.search(r"pip install torch==([\d.]+)", README.read_text()).group(1)
    dependencies = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    (torch,) = [d for d in dependencies if d.startswith("torch")]
    assert torch == f"torch>={pin[:pin.rindex('.')]}", (torch, pin)


def test_the_stated_bounds_are_the_codes():
    """Each row of the bounds table in guarantees.md names a constant and its value, and the
    constant has that value."""
    import importlib

    rows = re.findall(r"^  \| (.+?) \| ([\d,]+)[^|]*\| `([\w.]+)` \|$",
                      (DOCS / "guarantees.md").read_text(), re.M)
    assert len(rows) >= 10, rows
    for what, bound, constant in rows:
        module, name = constant.rsplit(".", 1)
        value = getattr(importlib.import_module(module), name)
        assert value == int(bound.replace(",", "")), (what, bound, constant, value)

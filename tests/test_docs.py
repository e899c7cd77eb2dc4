"""The README and the documentation site: their examples run as written and print what the
pages say they print (the numbers too, within a measured tolerance), every command-line
option is documented, the tables copied from records are the records', their links resolve,
and the site builds with no warning."""

import importlib
import re
import shlex
import subprocess
import sys
from pathlib import Path

import click
import pytest
from click.testing import CliRunner

from flowbelief.cli import main

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = ROOT / "docs"

# How far a printed number may be from the documented one: this fraction of
# max(|documented|, 1), plus one unit in the documented number's last digit (a rounding
# flip). The spreads were measured on the 2-core development machine on 2026-12-24 (commit
# a306eef), in the same unit: the largest difference of a printed number (at full precision
# where the page rounds) across {1, 2} threads (torch.set_num_threads) x {the compiled
# kernels, FLOWBELIEF_NATIVE=0}. Threads changed nothing; the kernels change the training's
# last bits, which a few hundred iterations carry into the third or fourth digit.
README_TOLERANCE = 0.01  # spread 2.4e-3 (the mode's y, 0.4512 / 0.4488); log-lik. 6e-6
TUTORIAL_TOLERANCE = 0.005  # spread 7.1e-4 (a mean's standard error, 6.0922 / 6.0965,
#   measured before MADE inputs were bounded)
OWN_DATA_TOLERANCE = 0.03  # spread 9.4e-3 (predict's covariance, 0.8574 / 0.848), 2.2e-2 with
#   bounded MADE inputs (the 0.997 HPD area, 43.72 / 44.7 without the compiled kernels)
TRAJECTORIES_TOLERANCE = 0.005  # spread 0 (bit-identical in all four): the tutorial's

NUMBER = r"[-+]?(?:\d{1,3}(?:,\d{3})+|\d+)(?:\.\d+)?(?:[eE][-+]?\d+)?"


def blocks(text: str, language: str) -> list[str]:
    return re.findall(rf"```{language}\n(.*?)```", text, re.S)


def snippets(text: str, language: str = "python") -> list[tuple[str, str | None]]:
    """Each ``language`` block of a page with what the page says it prints: the ``text``
    block after it, before the next block of that language (None where there is none)."""
    found = re.findall(r"```(\w*)\n(.*?)```", text, re.S)
    out = []
    for i, (kind, body) in enumerate(found):
        if kind != language:
            continue
        printed = None
        for later, later_body in found[i + 1:]:
            if later == language:
                break
            if later == "text":
                printed = later_body
                break
        out.append((body, printed))
    return out


def line_pattern(documented: str) -> tuple[str, list[str]]:
    """A regular expression for one documented line: its words as written (any spacing),
    each number a group, ``...`` any text; and the documented numbers, in order."""
    pattern, numbers = "", []
    for piece in re.split(rf"({NUMBER}|\.\.\.)", documented.strip()):
        if piece == "...":
            pattern += ".*?"
        elif re.fullmatch(NUMBER, piece):
            pattern += rf"\s*({NUMBER})"
            numbers.append(piece)
        else:
            pattern += r"\s*".join(re.escape(word) for word in re.split(r"\s+", piece))
    return pattern, numbers


def close(got: str, documented: str, tolerance: float) -> bool:
    """``got`` is within ``tolerance`` x max(|documented|, 1), plus one unit in the documented
    number's last digit, of ``documented``."""
    want = float(documented.replace(",", ""))
    mantissa = re.split(r"[eE]", documented)[0]
    digits = len(mantissa.split(".")[1]) if "." in mantissa else 0
    unit = 10.0 ** -digits * (10.0 ** int(re.split(r"[eE]", documented)[1])
                              if re.search(r"[eE]", documented) else 1.0)
    return abs(float(got.replace(",", "")) - want) <= tolerance * max(abs(want), 1.0) + unit


def assert_prints(printed: str, documented: str, tolerance: float) -> None:
    """``printed`` reads as ``documented``: line for line the same words, and every number
    ``close`` to the documented one."""
    got, want = printed.strip().splitlines(), documented.strip().splitlines()
    assert len(got) == len(want), (printed, documented)
    for got_line, want_line in zip(got, want, strict=True):
        pattern, numbers = line_pattern(want_line)
        match = re.fullmatch(pattern, got_line.strip())
        assert match, (got_line, want_line)
        for value, number in zip(match.groups(), numbers, strict=True):
            assert close(value, number, tolerance), (value, number, got_line, want_line)


def test_the_comparison_sees_a_changed_number_and_a_changed_word():
    documented = "log-likelihood -4.54 nats, coverage 0.934\nmean (m): [19.12  3.01]"
    assert_prints("log-likelihood -4.54 nats, coverage 0.935\nmean (m): [19.12 3.01]",
                  documented, 0.01)
    for changed in ("log-likelihood -4.61 nats, coverage 0.934\nmean (m): [19.12  3.01]",
                    "log-likelihood -4.54 nats, coverage 0.947\nmean (m): [19.12  3.01]",
                    "log-likelihood -4.54 nats, coverage 0.934\nmean (m): [19.34  3.01]",
                    "log-likelihood -4.54 bits, coverage 0.934\nmean (m): [19.12  3.01]",
                    "log-likelihood -4.54 nats, coverage 0.934"):
        with pytest.raises(AssertionError):
            assert_prints(changed, documented, 0.01)
    assert_prints("data  /tmp/x/tracks.h5 [test split]", "data  .../tracks.h5 [test split]", 0)


def run_commands(lines: list[str], cwd: Path, cut: bool = True) -> dict[str, str]:
    """Run shell lines, ``flowbelief`` ones in process (with ``cut``, learned models' training
    cut to 20 iterations); return what each ``flowbelief`` line printed."""
    runner, printed = CliRunner(), {}
    for line in lines:
        if not line.startswith("flowbelief "):
            subprocess.run(line, shell=True, check=True, cwd=cwd)  # noqa: S602
            continue
        args = shlex.split(line)[1:]
        learned = args[args.index("--model") + 1] not in ("ukf", "pf", "cv-kalman") \
            if "--model" in args else True
        if cut and args[0] == "train" and learned:
            if "--iterations" in args:
                del args[args.index("--iterations"):args.index("--iterations") + 2]
            args += ["--iterations", "20"]
        result = runner.invoke(main, args)
        assert result.exit_code == 0, (line, result.output)
        printed[line] = result.output
    return printed


def transcript(documented: str) -> dict[str, str]:
    """A documented ``$ command`` transcript: what each command prints."""
    sections = re.split(r"^\$ (.+)$", documented.strip(), flags=re.M)
    assert sections[0].strip() == "", sections[0]
    return dict(zip(sections[1::2], sections[2::2], strict=True))


def test_readme_example_prints_what_it_says(tmp_path, monkeypatch, capsys):
    """The "In 30 seconds" block runs, twice (re-runnable as written), and prints the
    README's lines and numbers."""
    section = README.read_text().split("## In 30 seconds", 1)[1]
    ((code, expected), *_) = snippets(section)
    assert expected is not None
    monkeypatch.chdir(tmp_path)
    for _ in range(2):
        exec(compile(code, "README.md", "exec"), {})  # noqa: S102
        assert_prints(capsys.readouterr().out, expected, README_TOLERANCE)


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


def test_own_data_page_prints_what_it_says(tmp_path, monkeypatch):
    """The page's commands, as written (500 iterations), print its transcript."""
    monkeypatch.chdir(tmp_path)
    own = (DOCS / "own-data.md").read_text()
    exec(compile(blocks(own, "python")[0], "own-data.md", "exec"), {})  # noqa: S102
    ((commands, documented),) = snippets(own, "bash")
    printed = run_commands(commands.strip().splitlines(), tmp_path, cut=False)
    expected = transcript(documented)
    assert len(expected) >= 2
    for command, output in expected.items():
        assert_prints(printed[command], output, OWN_DATA_TOLERANCE)
    assert (tmp_path / "runs" / "cv" / "evaluation.json").exists()


def test_tutorial_prints_what_it_says(tmp_path, monkeypatch, capsys):
    """Every Python block of the tutorial, in order, in one namespace, printing what the
    page shows after it."""
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    code = snippets((DOCS / "tutorial.md").read_text())
    assert len(code) >= 2
    for block, expected in code:
        exec(compile(block, "tutorial.md", "exec"), namespace)  # noqa: S102
        printed = capsys.readouterr().out
        if expected is not None:
            assert_prints(printed, expected, TUTORIAL_TOLERANCE)
    assert sum(expected is not None for _, expected in code) >= 2
    assert namespace["context"].grad is not None
    assert namespace["tracks"].count() == [0, 2]


def test_trajectories_page_prints_what_it_says(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    code = snippets((DOCS / "trajectories.md").read_text())
    for block, expected in code:
        exec(compile(block, "trajectories.md", "exec"), namespace)  # noqa: S102
        assert expected is not None
        assert_prints(capsys.readouterr().out, expected, TRAJECTORIES_TOLERANCE)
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



def commands(group: click.Group, prefix: str = "") -> dict[str, click.Command]:
    """Every command that runs, by its name on the command line (``benchmark eth-ucy``)."""
    out = {}
    for name, command in group.commands.items():
        if isinstance(command, click.Group):
            out.update(commands(command, f"{prefix}{name} "))
        else:
            out[prefix + name] = command
    return out


def synopsis(text: str, names: set[str]) -> dict[str, str]:
    """docs/cli.md's synopsis block, the lines of each command (with their indented
    continuations) joined, by command name."""
    out: dict[str, str] = {}
    current = None
    for line in blocks(text, "")[0].splitlines():
        if line.startswith("flowbelief "):
            words = line.split()
            current = next(n for n in (" ".join(words[1:3]), words[1]) if n in names)
            out[current] = out.get(current, "") + line + "\n"
        elif line.startswith(" ") and current is not None:
            out[current] += line + "\n"
        else:
            current = None
    return out


def test_every_option_of_every_command_is_in_the_synopsis():
    """Each option (its long name) and each choice of every command, read from the click
    objects, appears in that command's lines of docs/cli.md's synopsis."""
    every = commands(main)
    lines = synopsis((DOCS / "cli.md").read_text(), set(every))
    assert set(lines) == set(every), set(every) ^ set(lines)
    for name, command in every.items():
        for param in command.params:
            words = [o for o in [*param.opts, *param.secondary_opts] if o.startswith("--")]
            if isinstance(param.type, click.Choice):
                words += [str(choice) for choice in param.type.choices]
            for word in words:
                assert re.search(rf"(?<![\w-]){re.escape(word)}(?![\w-])", lines[name]), \
                    (name, param.name, word)


def test_the_tables_copied_from_records_are_the_records():
    """A table between ``<!-- NAME: python -m benchmarks.X --summarize FILE -->`` and
    ``<!-- /NAME -->`` is what that command prints from the committed record FILE."""
    found = 0
    for page in sorted(DOCS.glob("*.md")):
        for name, command, table in re.findall(
                r"<!-- (\w+): (python -m .*?) -->\n(.*?)\n<!-- /\1 -->", page.read_text(), re.S):
            words = command.split()
            assert words[:2] == ["python", "-m"] and words[3] == "--summarize", command
            assert len(words) == 5, f"{page.name}: {command} names no record"
            record = ROOT / words[4]
            assert record.exists(), (page.name, command)
            module = importlib.import_module(words[2])
            assert module.summarize(record).strip() == table.strip(), (page.name, name)
            found += 1
    assert found >= 3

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


def test_the_figures_are_where_formats_says():
    """The figures ``reproduce`` wrote for the committed full run (its metrics.json) are in
    ``DIR/figures/``, each named in docs/formats.md."""
    import json

    figures = json.loads((ROOT / "benchmarks/results/full/metrics.json").read_text())["figures"]
    text = (DOCS / "formats.md").read_text().split("## Reproduce directories", 1)[1]
    assert len(figures) >= 6
    for path in figures.values():
        folder, name = path.split("/")
        assert folder == "figures" and f"`{name}`" in text, path
        assert (ROOT / "benchmarks/results/full" / path).exists(), path


def test_the_streaming_timings_are_the_records():
    """The streaming update's timings in docs/speed.md and the tutorial are the committed
    records' ranges of medians (``python -m benchmarks.latency``, not rerun by the tests)."""
    import json

    def span(rounds, kinds=("rnn", "gru", "lstm"), digits=2) -> str:
        medians = [r[k]["median_ms"] for r in rounds for k in kinds]
        return f"{min(medians):.{digits}f}-{max(medians):.{digits}f}"

    records = ROOT / "benchmarks" / "results"
    two = json.loads((records / "speed-round-two.json").read_text())
    old = json.loads((records / "streaming-latency.json").read_text())
    compiled = [two["streaming_latency_compiled"]["results"]]
    speed, tutorial = (DOCS / "speed.md").read_text(), (DOCS / "tutorial.md").read_text()
    after, eager = span(two["streaming_latency"]["after"]), span(compiled)
    with_compile = span(compiled, ("rnn-compiled", "gru-compiled", "lstm-compiled"))
    for text in (f"{after} ms", f"from {span(two['streaming_latency']['before'])} ms",
                 f"{with_compile} against {eager} ms", f"{span(old['after'])} ms"):
        assert text in " ".join(speed.split()), text
    for text in (f"{after[:4]}-{eager[-4:]} ms", f"{with_compile} ms",
                 f"{span(old['after'], digits=1)} ms"):
        assert text in " ".join(tutorial.split()), text

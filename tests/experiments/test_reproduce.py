"""The tiny profile of `reproduce` end to end: every table cell and figure is produced."""

import itertools
import json
import os
import re
from pathlib import Path

import pytest
from click.testing import CliRunner

from flowbelief.cli import main
from flowbelief.config import ConfigError
from flowbelief.experiments import load_profile
from flowbelief.schema import dotted


def test_shipped_profiles_load_and_extend():
    quick, full, tiny = (load_profile(n) for n in ("quick", "full", "tiny"))
    # full adds only its ablation's intermediate steps to quick's runs
    assert {r.name for r in quick.runs} == {r.name for r in tiny.runs} == \
        {r.name for r in full.runs if not r.name.startswith("ablation-")}
    assert {r.name for r in full.runs} - {r.name for r in quick.runs} == {
        "ablation-inputs", "ablation-optimizer", "ablation-size", "ablation-iterations"}
    assert full.datasets["bimodal"]["trajectories"] == 100_000
    assert full.run("history-lstm").config["train"]["iterations"] == 10_000
    assert full.run("temporal-flow").config["train"]["iterations"] == 3_000
    assert len(quick.run("history-lstm").seeds) >= 3
    assert all(r.seeds == (0,) for r in tiny.runs if r.name != "temporal-mdn")


def test_the_paper_models_keep_the_paper_sizes_and_optimizer():
    """flowbelief's defaults are larger and decay the rate; reproduce's paper models do not."""
    for name in ("quick", "full"):
        profile = load_profile(name)
        for run in ("history-rnn", "history-gru", "history-lstm", "history-transformer-encdec",
                    "temporal-flow"):
            config = profile.run(run).run_config("d.h5", 0, profile.defaults)
            assert config.model.flow.hidden == (4,) and config.model.flow.residual_blocks == 2
            assert config.train.lr == 1e-3 and config.train.schedule == "constant"
            if run != "temporal-flow":
                assert (config.model.conditioner.hidden, config.model.conditioner.embedding) \
                    == (4, 4)
        best = profile.run("history-best").run_config("d.h5", 0, profile.defaults)
        assert best.model.conditioner.hidden == 16 and best.model.flow.hidden == (16,)
        assert best.train.lr == 3e-3 and best.train.schedule == "cosine"


def test_the_full_profile_runs_the_papers_batch_and_the_presets_exactly():
    """``--full`` is the paper's settings (batch 2,048; 10,000 / 3,000 iterations; 3 seeds)
    and its best runs are the presets that ``train --preset`` trains, key for key."""
    from flowbelief.config import RunConfig, merge
    from flowbelief.presets import preset

    profile = load_profile("full")
    for run in ("temporal-flow", "temporal-mdn", "temporal-cvae", "history-rnn",
                "history-gru", "history-lstm", "history-transformer-encdec",
                "history-transformer", "history-mdn"):
        spec = profile.run(run)
        config = spec.run_config("d.h5", 0, profile.defaults)
        assert config.train.batch_size == 2048, run
        assert config.train.iterations == (3000 if run.startswith("temporal") else 10000)
        assert spec.seeds == (0, 1, 2), run
    for run in ("history-best", "known-time-best", "filter-best"):
        spec = profile.run(run)
        assert spec.seeds == (0, 1, 2)
        for seed in spec.seeds:
            ours = spec.run_config("d.h5", seed, profile.defaults).to_dict()
            trained = RunConfig.from_dict(merge(preset(run), {"data": {"path": "d.h5"},
                                                              "train": {"seed": seed}}))
            assert ours == trained.to_dict(), run


def test_the_full_ablation_changes_one_thing_a_step():
    """Each step of ``--full``'s ablation differs from the one before in exactly the keys
    its change names, for every seed, and all are measured against the particle filter."""
    profile = load_profile("full")
    changed = [
        {"model.inputs.deltas", "model.inputs.reference", "model.inputs.time"},
        {"train.lr", "train.schedule"},
        {"model.conditioner.hidden", "model.conditioner.embedding", "model.flow.hidden",
         "model.flow.residual_blocks"},
        {"train.iterations", "train.eval_every", "train.val_size"},
        {"model.kind"},
    ]
    steps = [profile.run(step.run) for step in profile.ablation]
    assert [s.name for s in steps][0::5] == ["history-lstm", "history-best"]
    assert len(steps) == len(changed) + 1
    for before, after, keys in zip(steps[:-1], steps[1:], changed, strict=True):
        assert after.seeds == before.seeds == (0, 1, 2)
        assert profile.reference(after).name == profile.reference(before).name == "history-pf"
        for seed in after.seeds:
            a = dotted(before.run_config("d.h5", seed, profile.defaults).to_dict())
            b = dotted(after.run_config("d.h5", seed, profile.defaults).to_dict())
            differ = {k for k in a.keys() | b.keys() if a.get(k) != b.get(k)}
            assert differ == keys, (after.name, differ)


def test_bad_ablations(tmp_path):
    bad = tmp_path / "bad.toml"
    cases = {
        'steps = [{ run = "history-lstm" }]': "at least two",
        'steps = [{ run = "history-lstm" }, { run = "nope" }]': "'nope' names no run",
        'steps = [{ run = "history-lstm" }, { run = "history-lstm" }]': "listed twice",
        'steps = [{ run = "history-lstm" }, { run = "known-time-best" }]':
            "different reference runs",
        'steps = [{ run = "history-lstm" }, { run = "temporal-flow" }]': "no reference run",
        'steps = [{ run = "history-lstm" }, { run = "history-best", why = 1 }]':
            "each step is",
        'order = 1': "unknown keys",
    }
    for text, message in cases.items():
        bad.write_text(f'[profile]\nextends = "quick"\n[ablation]\n{text}\n')
        with pytest.raises(ConfigError, match=message):
            load_profile(bad)
    bad.write_text('[profile]\nextends = "quick"\n[overrides.history-lstm]\nagainst = "x"\n')
    with pytest.raises(ConfigError, match="against = 'x' names no run"):
        load_profile(bad)


def test_bad_profiles(tmp_path):
    with pytest.raises(ConfigError, match="unknown profile"):
        load_profile("nonexistent")
    bad = tmp_path / "bad.toml"
    bad.write_text('[profile]\nextends = "quick"\n[overrides.no-such-run]\nseeds = [1]\n')
    with pytest.raises(ConfigError, match="no-such-run"):
        load_profile(bad)
    bad.write_text('[profile]\nextends = "quick"\n[overrides.history-lstm]\n'
                   'config = { train = { iterations = -1 } }\n')
    with pytest.raises(ConfigError, match="history-lstm.*iterations"):
        load_profile(bad)


def _record_figures(monkeypatch) -> dict:
    """Make ``draw_figures`` record each figure's panel titles and layout as it saves it:
    ``{file name: {"titles", "overlaps", "legends_on_panels"}}``."""
    from flowbelief.experiments import figures

    from .test_figures import overlaps

    seen = {}
    save = figures.save_figure

    def recording(fig, path):
        fig.canvas.draw()
        renderer = fig.canvas.get_renderer()
        legends_on_panels = [
            ax.get_title() for ax in fig.axes if ax.get_visible() and ax.get_legend()
            and ax.get_legend().get_window_extent(renderer).overlaps(
                ax.get_window_extent(renderer))]
        seen[Path(path).name] = {
            "titles": [ax.get_title() for ax in fig.axes if ax.get_visible()],
            "overlaps": overlaps(fig), "legends_on_panels": legends_on_panels}
        return save(fig, path)

    monkeypatch.setattr(figures, "save_figure", recording)
    return seen


@pytest.mark.slow
def test_tiny_reproduce_end_to_end(tmp_path, monkeypatch):
    out = tmp_path / "out"
    drawn = _record_figures(monkeypatch)
    result = CliRunner().invoke(main, ["reproduce", "--profile", "tiny", "--out", str(out),
                                       "-q"])
    assert result.exit_code == 0, result.output
    metrics = json.loads((out / "metrics.json").read_text())
    report = (out / "report.md").read_text()
    profile = load_profile("tiny")
    # Fig. 4 shows the particle filter (the ceiling) beside the models, first
    ceiling = profile.run("history-pf").label
    history = drawn["history_hpd.png"]
    assert history["titles"][0].startswith(ceiling)
    assert len(history["titles"]) == sum(r.table == "II" for r in profile.runs)
    # x labels clear of the titles below; the calibration legends off the curves
    assert history["overlaps"] == [] and drawn["hpd_t13.png"]["overlaps"] == []
    assert drawn["calibration.png"]["legends_on_panels"] == []
    # a fresh run reused nothing and says so; runs and settings are tables, not reprs
    assert "reused" not in report.lower()
    assert "every run was trained and scored by this invocation" in report
    assert "{'" not in report and "': " not in report
    assert "| `history-pf` | particle filter (Bayes-optimal ceiling) | 0 |" in report
    # the tiny profile's KL estimates (6 points) fall below 0: the note says why
    if any(r["summary"].get("kl_t13_mean", 0) < 0 or r["summary"].get(
            "kl_noise_floor_mean", 0) < 0 for r in metrics["runs"].values()):
        assert "*Negative KL" in report and "noise floor" in report
    assert set(metrics["runs"]) == {r.name for r in profile.runs}
    for name, run in metrics["runs"].items():
        summary = run["summary"]
        assert summary["log_likelihood_std"] == summary["log_likelihood_std"], name  # not NaN
        assert set(summary["coverage"]) == {"0.68", "0.95", "0.997"}
        assert run["label"] in report
        if run["table"] == "I":
            assert "kl_t13_mean" in summary and "kl_noise_floor_mean" in summary, name
    # no empty table cells
    for line in report.splitlines():
        if line.startswith("| ") and "---" not in line and "noise floor" not in line:
            cells = [c.strip() for c in line.strip("|").split("|")]
            assert all(cells), line
    assert "gap to ceiling" in report and "How far from the ceiling" in report
    # gaps to the ceiling are paired on the same held-out pairs, with a standard error
    ceilings = {(r["table"], r["variant"]) for r in metrics["runs"].values() if r["ceiling"]}
    for name, run in metrics["runs"].items():
        if (run["table"], run["variant"]) in ceilings and not run["ceiling"]:
            summary = run["summary"]
            assert summary["gap_to_ceiling_n"] == summary["n"], name
            assert summary["gap_to_ceiling_se"] > 0, name
    # the ablation: each step's paired gap per seed, and its gain over the step before
    assert [s["run"] for s in metrics["ablation"]["steps"]] == ["history-lstm", "history-best"]
    first, second = (metrics["runs"][n]["summary"]["gap_to_ceiling_seeds"]["0"]
                     for n in ("history-lstm", "history-best"))
    assert "## What bought what" in report
    assert f"| 1 | `history-best` | + everything of history-best | 1 | {second:.3f} |" in report
    assert f"| {first - second:.3f} |" in report
    # the joint 12-step beliefs: their section and figure (tests/experiments/test_trajectory)
    assert "## Joint 12-step beliefs (bimodal dataset)" in report
    for key in ("datasets", "hpd_t13", "history_hpd", "loss_curves", "calibration",
                "belief_gif", "trajectories"):
        path = out / metrics["figures"][key]
        assert path.stat().st_size > 1000, key
        assert f"]({metrics['figures'][key]})" in report
    assert re.search(r"torch \d+\.\d+", report) and "## How this was made" in report
    # a re-run reuses everything
    again = CliRunner().invoke(main, ["reproduce", "--profile", "tiny", "--out", str(out),
                                      "-q"])
    assert again.exit_code == 0
    assert "[data]" in again.output and "[train]" not in again.output
    assert "[evaluate]" not in again.output
    # ... and the report says so, naming the runs
    line = next(x for x in (out / "report.md").read_text().splitlines()
                if x.startswith("This invocation"))
    items = sum(len(r.seeds) for r in profile.runs)
    assert f"all {items} trained runs" in line and "reused, not retrained" in line
    assert all(f"`{r.name}` (seed" in line for r in profile.runs)
    # the report and figures are listed with their SHA-256 in metrics.json, written last;
    # --status checks them and names a figure that a later invocation left half-replaced
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics["manifest"]) == {"report.md", *metrics["figures"].values()}
    status = CliRunner().invoke(main, ["reproduce", "--profile", "tiny", "--out", str(out),
                                       "--status"])
    assert status.exit_code == 0, status.output
    assert "match the manifest in metrics.json" in status.output
    figure = out / metrics["figures"]["calibration"]
    figure.write_bytes(figure.read_bytes() + b"x")
    status = CliRunner().invoke(main, ["reproduce", "--profile", "tiny", "--out", str(out),
                                       "--status"])
    assert status.exit_code == 1 and "Traceback" not in status.output
    assert "calibration.png" in status.output and "manifest" in status.output


def test_sharded_reproduce_collects(tmp_path):
    from flowbelief.experiments.reproduce import run_dir

    out = tmp_path / "out"
    runner = CliRunner()
    profile = load_profile("tiny")
    items = [(spec, seed) for spec in profile.runs for seed in spec.seeds]

    def finished() -> set:
        return {(s.name, seed) for s, seed in items
                if (run_dir(out, s, seed) / "metrics.json").exists()}

    seen = []
    for shard in ("1/2", "2/2"):
        result = runner.invoke(main, ["reproduce", "--profile", "tiny", "--out", str(out),
                                      "--shard", shard, "-q"])
        assert result.exit_code == 0, result.output
        assert f"shard {shard}" in result.output and not (out / "report.md").exists()
        seen.append(finished() - set().union(*seen))
    assert len(seen[0]) == (len(items) + 1) // 2 and len(seen[0] | seen[1]) == len(items)
    collected = runner.invoke(main, ["reproduce", "--profile", "tiny", "--out", str(out)])
    assert collected.exit_code == 0, collected.output
    assert "[train]" not in collected.output and (out / "report.md").exists()
    assert "[evaluate]" not in collected.output


def test_runs_copied_from_another_machine_keep_their_scores(tmp_path):
    """Shards written elsewhere and copied in (the copies newer than their scores) are
    collected without training or scoring again; a run whose model is not the one its
    scores name is scored again."""
    import shutil
    import time

    from flowbelief.experiments.reproduce import run_dir
    from flowbelief.files import read_json, write_json

    here, there = tmp_path / "here", tmp_path / "there"
    runner = CliRunner()
    for out, shard in ((here, "1/2"), (there, "2/2")):
        result = runner.invoke(main, ["reproduce", "--profile", "tiny", "--out", str(out),
                                      "--shard", shard, "-q"])
        assert result.exit_code == 0, result.output
    # what a copy between machines does: every file new
    for source in [*(there / "data").iterdir(), *(there / "runs").glob("*/seed*")]:
        target = here / source.relative_to(there)
        if not target.exists():
            (shutil.copytree if source.is_dir() else shutil.copy)(source, target)
    later = time.time() + 60
    for model in (here / "runs").glob("*/seed*/model.pt"):
        os.utime(model, (later, later))  # newer than the evaluation beside it
    collected = runner.invoke(main, ["reproduce", "--profile", "tiny", "--out", str(here),
                                     "-q"])
    assert collected.exit_code == 0, collected.output
    assert "[train]" not in collected.output and "[evaluate]" not in collected.output
    spec = load_profile("tiny").run("history-lstm")
    evaluation = run_dir(here, spec, 0) / "evaluation.json"
    saved = read_json(evaluation)
    write_json({**saved, "model_fingerprint": "sha256:" + "0" * 64}, evaluation)  # another model's
    again = runner.invoke(main, ["reproduce", "--profile", "tiny", "--out", str(here), "-q"])
    assert again.exit_code == 0, again.output
    assert again.output.count("[evaluate]") == 1 and \
        "[evaluate] history-lstm seed 0" in again.output
    assert read_json(evaluation)["model_fingerprint"] == saved["model_fingerprint"]


def test_bad_shards_are_named(tmp_path):
    runs = sum(len(r.seeds) for r in load_profile("tiny").runs)
    for shard, message in [("3/2", "1 <= I <= N"), ("0/2", "1 <= I <= N"),
                           ("a/b", "I/N"), ("2", "I/N"),
                           (f"1/{runs + 1}", f"the profile has {runs} runs")]:
        result = CliRunner().invoke(main, ["reproduce", "--profile", "tiny", "--out",
                                           str(tmp_path / "o"), "--shard", shard])
        assert result.exit_code != 0 and message in result.output, (shard, result.output)
        assert not (tmp_path / "o" / "runs").exists()


def test_a_shard_leaves_a_run_that_another_process_writes(tmp_path, capsys):
    """Two writers never share a run: a shard skips (and names) a run whose lock another
    process holds, and trains it once the lock is free; a collecting reproduce is refused."""
    from flowbelief.experiments.reproduce import reproduce_shard, run_dir, run_items
    from flowbelief.locks import exclusive

    profile = load_profile("tiny")
    items = run_items(list(profile.runs))
    index = next(i for i, (s, _) in enumerate(items, 1) if s.name == "history-ukf")
    shard = f"{index}/{len(items)}"  # this shard is history-ukf alone
    out = tmp_path / "out"
    spec = profile.run("history-ukf")
    directory = run_dir(out, spec, 0)
    with exclusive(directory):  # another writer (a lock is per open file, so this counts)
        done = reproduce_shard("tiny", out, shard, progress=False)
        assert done["runs"] == [] and done["busy"] == ["history-ukf/seed0"]
        assert not (directory / "metrics.json").exists()
        assert "in use by process" in capsys.readouterr().err
        first, seed = items[0]  # a collecting reproduce stops at the first held run
        with exclusive(run_dir(out, first, seed)):
            refused = CliRunner().invoke(main, ["reproduce", "--profile", "tiny", "--out",
                                                str(out), "-q"])
        assert refused.exit_code != 0 and f"{first.name} seed {seed}" in refused.output \
            and "in use by process" in refused.output, refused.output
    done = reproduce_shard("tiny", out, shard, progress=False)
    assert done["runs"] == ["history-ukf/seed0"] and done["busy"] == []
    assert (directory / "metrics.json").exists() and (directory / "evaluation.json").exists()


def test_a_dataset_being_simulated_is_waited_for(tmp_path, monkeypatch):
    """A shard that finds another process simulating its dataset waits for that file
    instead of writing it a second time."""
    import importlib
    import threading

    from flowbelief.locks import exclusive

    reproduce = importlib.import_module("flowbelief.experiments.reproduce")

    monkeypatch.setattr(reproduce, "DATASET_WAIT_S", 0.05)
    profile = load_profile("tiny")
    path = tmp_path / "data" / "bimodal.h5"
    lock = exclusive(path)
    lock.__enter__()
    result = {}
    worker = threading.Thread(target=lambda: result.update(
        reproduce.make_datasets(profile, tmp_path, only={"bimodal"})))
    worker.start()
    worker.join(0.5)
    assert worker.is_alive() and not path.exists()  # waiting, not simulating
    path.write_bytes(b"the other process's file")
    lock.__exit__(None, None, None)
    worker.join(30)
    assert not worker.is_alive() and result == {"bimodal": path}
    assert path.read_bytes() == b"the other process's file"  # kept, not simulated again


def test_status_shows_each_item_and_the_shards_left(tmp_path):
    """``reproduce --status`` reads where each (run, seed) stands, numbered as ``--shard``
    counts them, and names the shards still to run; it trains nothing."""
    from flowbelief.experiments.reproduce import reproduce_shard, run_items

    profile = load_profile("tiny")
    items = run_items(list(profile.runs))
    n = len(items)
    ukf = next(i for i, (s, _) in enumerate(items, 1) if s.name == "history-ukf")
    pf = next(i for i, (s, _) in enumerate(items, 1) if s.name == "history-pf")
    out = tmp_path / "out"
    reproduce_shard("tiny", out, f"{ukf}/{n}", progress=False)
    reproduce_shard("tiny", out, f"{pf}/{n}", progress=False)
    lstm = next(i for i, (s, _) in enumerate(items, 1) if s.name == "history-lstm")
    gru = next(i for i, (s, _) in enumerate(items, 1) if s.name == "history-gru")
    for name, rate in (("history-lstm", "0.5"), ("history-gru", "")):  # as killed runs leave them
        started = out / "runs" / name / "seed0"
        started.mkdir(parents=True)
        (started / "config.toml").write_text("")
        (started / "loss.csv").write_text("iteration,train_loss,it_per_s\n"
                                          f"25,1.0,0.25\n50,0.9,{rate}\n")
    mdn = [i for i, (s, _) in enumerate(items, 1) if s.name == "temporal-mdn"]
    trained = out / "runs" / "temporal-mdn" / "seed0"  # as a finished seed leaves it
    trained.mkdir(parents=True)
    from flowbelief.files import write_json
    write_json({"train_time_s": 150.0}, trained / "metrics.json")
    from flowbelief.locks import exclusive
    from flowbelief.runs.pipeline import paired_gap

    with exclusive(out / "runs" / "history-lstm" / "seed0"):  # a live writer of that run
        result = CliRunner().invoke(main, ["reproduce", "--profile", "tiny", "--out",
                                           str(out), "--status"])
    assert result.exit_code == 0, result.output
    lines = result.output.splitlines()
    scored = json.loads((out / "runs" / "history-ukf" / "seed0" / "evaluation.json").read_text())
    gap = paired_gap(out / "runs" / "history-pf" / "seed0" / "pairs.npz",
                     out / "runs" / "history-ukf" / "seed0" / "pairs.npz")
    side = "below" if gap["difference"] >= 0 else "above"
    assert re.match(rf"\s*{ukf}\s+history-ukf\s+seed 0\s+scored "
                    rf"{scored['log_likelihood_std']:.3f} ± "
                    rf"{scored['log_likelihood_std_se']:.3f}, {abs(gap['difference']):.3f} ± "
                    rf"{gap['difference_se']:.3f} nats {side} history-pf \(paired\)$",
                    lines[ukf - 1]), lines[ukf - 1]
    assert re.match(rf"\s*{pf}\s+history-pf\s+seed 0\s+scored -?\d+\.\d{{3}} ± "
                    r"\d\.\d{3}$", lines[pf - 1]), lines[pf - 1]  # the reference: no gap
    # iterations of 2 left at the last logged speed (0.5 it/s): the run is past them
    assert lines[lstm - 1].endswith(f"training (iteration 50 of 2, 0.50 it/s, about 0 s "
                                    f"left), being written by process {os.getpid()}")
    assert lines[gru - 1].endswith("training (iteration 50 of 2)")  # no speed, no writer
    assert lines[mdn[0] - 1].endswith("seed 0  trained in 2.5 min, not scored yet")
    # a seed not started takes as long as its run's trained seeds took
    assert lines[mdn[1] - 1].endswith("seed 1  not started (about 2.5 min of training, as "
                                      "its trained seeds took)")
    assert all("about" not in lines[i - 1] for i in range(1, n + 1)
               if i not in (lstm, mdn[1]))  # nothing else has a measure to go by
    # lstm (0 s left) and mdn's seed 1; gru has no speed and the rest no trained seed
    assert lines[-2] == (f"training left: about 2.5 min of one process at the speeds "
                         f"measured so far, over 2 items; {n - 5} more not estimated (no "
                         f"seed of their run has trained yet); scoring not included")
    assert f"2 scored, 1 trained, 2 training, {n - 5} not started of {n}" in lines[-1]
    def spans(items: list[int]) -> str:  # [1, 2, 3, 5] as "1-3, 5"
        groups = [list(g) for _, g in itertools.groupby(items, key=lambda i: i - items.index(i))]
        return ", ".join(str(g[0]) if len(g) == 1 else f"{g[0]}-{g[-1]}" for g in groups)

    left = [i for i in range(1, n + 1) if i not in (ukf, pf)]
    assert lines[-1].endswith(f"--shard I/{n} for I in {spans(left)}")
    assert sorted(p.name for p in (out / "runs").iterdir()) == [
        "history-gru", "history-lstm", "history-pf", "history-ukf", "temporal-mdn"]
    # scores made with other settings than the profile's (it changed since): to score again
    from flowbelief.files import read_json
    scored["settings"] = {**read_json(out / "runs" / "history-ukf" / "seed0" /
                                      "evaluation.json")["settings"], "coverage_contexts": 7}
    write_json(scored, out / "runs" / "history-ukf" / "seed0" / "evaluation.json")
    again = CliRunner().invoke(main, ["reproduce", "--profile", "tiny", "--out", str(out),
                                      "--status"]).output.splitlines()
    assert again[ukf - 1].endswith("(paired); scored with evaluation settings other than the "
                                   "profile's: its shard (or collecting) scores it again")
    assert not again[pf - 1].endswith("scores it again")
    assert "2 scored (1 with other evaluation settings), 1 trained" in again[-1]
    assert again[-1].endswith(f"--shard I/{n} for I in {spans(sorted(left + [ukf]))}")
    bad = CliRunner().invoke(main, ["reproduce", "--profile", "tiny", "--out", str(out),
                                    "--status", "--shard", "1/2"])
    assert bad.exit_code != 0 and "--status only reads" in bad.output


def _summarize_before(results):
    """reproduce.summarize before its keys were the Scores fields' metadata (verbatim)."""
    import numpy as np

    SUMMARY_KEYS = ("log_likelihood", "log_likelihood_std", "kl_t13_mean", "log_likelihood_t13",  # noqa: N806
                    "log_likelihood_t13_std", "kl_noise_floor_mean",
                    # the trajectory task's (joint H-step beliefs)
                    "log_likelihood_per_step", "min_ade_20", "min_fde_20", "ade_1", "fde_1",
                    "kde_nll", "energy_score", "nonfinite_samples")
    summary: dict = {"seeds": sorted(results)}
    for key in SUMMARY_KEYS:
        values = [r[key] for r in results.values() if key in r]
        if values:
            summary[key] = float(np.mean(values))
            summary[f"{key}_seed_std"] = float(np.std(values, ddof=1)) if len(values) > 1 \
                else None
    first = results[min(results)]
    for key in ("log_likelihood_se", "log_likelihood_std_se", "kl_t13_std",
                "kl_noise_floor_std", "log_likelihood_t13_se", "log_likelihood_is_bound", "n",
                "steps", "coverage_contexts", "min_ade_20_se", "min_fde_20_se", "ade_1_se",
                "fde_1_se", "kde_nll_se"):
        if key in first:
            summary[key] = first[key]
    for key in ("coverage", "final_coverage"):  # final_coverage: the trajectory task's
        if key in first:
            summary[key] = {level: float(np.mean([r[key][level] for r in results.values()]))
                            for level in first[key]}
    summary["train_time_s"] = float(np.mean([r.get("training", {}).get("train_time_s", 0.0)
                                             for r in results.values()]))
    return summary


@pytest.mark.parametrize("name", ["temporal-flow", "temporal-cvae", "history-lstm-against",
                                  "trajectory-flow", "filter-ukf", "reproduce-history-best"])
def test_the_seed_summary_is_the_one_before(name):
    """``summarize`` over the Scores fields' ``seeds`` metadata gives the summary its two
    key lists gave, for one seed and for three (each metric moved by the seed)."""
    from flowbelief.evaluation.scores import Scores
    from flowbelief.experiments.reproduce import summarize

    recorded = json.loads((Path(__file__).parents[1] / "evaluation" /
                           "scores_recorded.json").read_text())[name]
    seeds = {}
    for seed in range(3):
        scores = {k: v + 0.125 * seed if isinstance(v, float) else v
                  for k, v in recorded.items()}
        scores["coverage"] = {k: v - 0.0625 * seed for k, v in recorded["coverage"].items()}
        scores["training"] = {"train_time_s": 10.0 + seed}
        seeds[seed] = scores
    for chosen in ({0: seeds[0]}, seeds):
        before = _summarize_before(chosen)
        now = summarize({seed: Scores.from_dict(s) for seed, s in chosen.items()})
        assert now == before
        assert set(now) == set(before)

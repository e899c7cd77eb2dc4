"""The commands on a run directory: ``evaluate``, ``predict``, ``plot-loss``,
``plot-calibration`` and ``export``."""

from __future__ import annotations

__all__ = ["evaluate", "export_command", "plot_calibration", "plot_loss", "predict"]

from pathlib import Path
from typing import TYPE_CHECKING

import click

from flowbelief import registry
from flowbelief.cli.common import (
    SEED,
    FlowbeliefCLIError,
    Integer,
    check_outputs,
    device_option,
    fail_cleanly,
    locking,
    run_files,
    threads_option,
)
from flowbelief.limits import MAX_DRAWS

if TYPE_CHECKING:  # the annotations' types only: these import torch, --help must not
    from collections.abc import Callable

    import numpy as np

    from flowbelief.belief import Belief
    from flowbelief.runs.estimator import TrainedEstimator


@click.command()
@click.argument("run_dir", type=click.Path(file_okay=False, path_type=Path))
@click.option("--data", type=click.Path(dir_okay=False, path_type=Path),
              help="trajectories to score on [default: the run's own file, test split]")
@click.option("--split", type=click.Choice(["test", "val", "train", "all"]), default="test",
              show_default=True, help="with the run's own data file: which part to score")
@click.option("--seed", type=SEED, default=0, show_default=True,
              help="seed of the Monte-Carlo parts (coverage samples, KL draws)")
@click.option("--kl-draws", type=click.IntRange(min=1), default=10, show_default=True,
              help="temporal task: repeated KL estimates")
@click.option("--coverage-contexts", type=click.IntRange(min=1), default=2000,
              show_default=True, help="held-out pairs used for HPD coverage")
@click.option("--against", type=click.Path(file_okay=False, path_type=Path),
              help="another run of the same task (e.g. the particle filter, --model pf): "
                   "the paired difference of the log-likelihoods on the same pairs, with its "
                   "standard error clustered by trajectory")
@click.option("--json", "as_json", is_flag=True, help="print one JSON object")
@click.option("--accept-data-change", is_flag=True,
              help="score the run's own data file even though its fingerprint differs from "
                   "the one the run was trained on")
@device_option
@threads_option
@fail_cleanly
@locking("run_dir")
def evaluate(run_dir: Path, data: Path | None, split: str, seed: int, kl_draws: int,
             coverage_contexts: int, against: Path | None, as_json: bool,
             accept_data_change: bool, device: str | None) -> None:
    """Score RUN_DIR on held-out data (also written to RUN_DIR: evaluation.json for its own
    test split, evaluation-SPLIT.json for another split, evaluation-FILE-HASH.json for
    another data file)."""
    # here, not at the top: the library imports torch; --help must not
    import json

    from flowbelief.evaluation.render_scores import render
    from flowbelief.evaluation.scores import Scores
    from flowbelief.files import write_json
    from flowbelief.runs.pipeline import evaluate_run

    result = evaluate_run(run_dir, data, split=split, seed=seed, kl_draws=kl_draws,
                          coverage_contexts=coverage_contexts, against=against,
                          device=device, accept_data_change=accept_data_change, write=False)
    # the scores first, then the file: a run that cannot be written still shows them
    target = run_dir / result["evaluation_file"]
    if as_json:
        click.echo(json.dumps(result, sort_keys=True))
        write_json(result, target)
        return
    scores = Scores.from_dict(result)  # the typed scores, rendered from their fields
    for line in render(scores, learned=registry.kind(scores.run.model).learned):
        click.echo(line)
    write_json(result, target)


@click.command()
@click.argument("run_dir", type=click.Path(file_okay=False, path_type=Path))
@click.option("--history", type=click.Path(dir_okay=False, path_type=Path),
              help="CSV (or Parquet) with a time column and the model's observation columns "
                   "(time,obs_x,obs_y for simulated data; imported data: its own names); "
                   "other columns are ignored")
@click.option("--at", type=float, default=None,
              help="the target time (models trained with --known-time; the temporal task's t)")
@click.option("--plot", type=click.Path(dir_okay=False, path_type=Path),
              help="draw the HPD regions over the observations to this PNG")
@click.option("--samples", type=Integer(1, MAX_DRAWS), default=None,
              help="also draw N samples from the belief (with --out)")
@click.option("--out", "-o", type=click.Path(dir_okay=False, path_type=Path),
              help="CSV file for the samples")
@click.option("--seed", type=SEED, default=0, show_default=True)
@click.option("--force", is_flag=True, help="overwrite existing --out and --plot files (never "
                                            "an input)")
@device_option
@fail_cleanly
@locking("out", "plot")
def predict(run_dir: Path, history: Path | None, at: float | None, plot: Path | None,
            samples: int | None, out: Path | None, seed: int, force: bool,
            device: str | None) -> None:
    """Print the belief of RUN_DIR's model for one history: mean, covariance, modes and the
    areas of its highest-density regions."""
    # here, not at the top: the library imports torch; --help must not
    from flowbelief.evaluation import prediction
    from flowbelief.runs.estimator import load

    if (samples is None) != (out is None):
        raise FlowbeliefCLIError("--samples and --out go together")
    if out is not None and plot is not None and out.resolve() == plot.resolve():
        raise FlowbeliefCLIError(f"--out and --plot name the same file ({out})")
    check_outputs([out, plot], force, [("--history", history), *run_files(run_dir)])
    estimator = load(run_dir, device=device)
    if not estimator.task.sequence:
        if at is None:
            raise FlowbeliefCLIError("a temporal model needs --at T (the time to predict)")
        belief = estimator.belief(at, seed=seed)
        times = observations = None
    else:
        if history is None:
            raise FlowbeliefCLIError("this model needs --history FILE.csv")
        from flowbelief.data.importers import read_history  # pyarrow, for a table

        names = dict.fromkeys(["time", estimator.time_name, "t"])
        times, observations = read_history(history, estimator.observation_names, list(names))
        belief = estimator.belief(times, observations, at=at, seed=seed)
    if estimator.task.joint_steps is not None:
        _predict_paths(estimator, belief, observations, plot, samples, out, seed)
        return
    names = prediction.target_names(estimator, belief.dim)
    units = prediction.units(estimator, names)
    what = estimator.task.predicted(at)
    for line in prediction.belief_lines(belief, names, units, what):
        click.echo(line)
    if plot is not None:
        if belief.dim != 2:
            raise FlowbeliefCLIError(f"--plot draws 2-D beliefs; this model's target has "
                                     f"{belief.dim} dimensions")
        prediction.plot_belief(belief, observations, estimator, names, units, at, plot)
        click.echo(f"wrote {plot}")
    if samples is not None:
        prediction.write_samples(belief, samples, seed, names, out)
        click.echo(f"wrote {samples} samples to {out}")


def _predict_paths(estimator: TrainedEstimator, belief: Belief, observations: np.ndarray | None,
                   plot: Path | None, samples: int | None, out: Path | None, seed: int
                   ) -> None:
    """``predict`` for a trajectory model: the mean path with its spread per step, a figure
    of sampled paths coloured by their joint log-density, samples as rows of paths."""
    from flowbelief.evaluation import prediction  # here: it imports torch; --help must not

    for line in prediction.path_lines(estimator, belief):
        click.echo(line)
    if plot is not None:
        d = estimator.task.event_shape[-1]
        if d != 2:
            raise FlowbeliefCLIError(f"--plot draws 2-D paths; this model's steps have {d} "
                                     "values")
        columns = list(estimator.task.target)
        prediction.plot_sampled_paths(belief, observations, estimator, columns,
                                      prediction.units(estimator, columns), plot, seed)
        click.echo(f"wrote {plot}")
    if samples is not None:
        prediction.write_samples(belief, samples, seed,
                                 prediction.path_sample_columns(estimator), out)
        click.echo(f"wrote {samples} sampled paths to {out} (a row per path)")


def _figure_command(name: str, default: str) -> Callable[[Callable], click.Command]:
    """A command drawing one figure of a run: ``RUN_DIR``, ``--out`` (by default
    ``RUN_DIR/<default>``, redrawn each time), ``--force``, clean failures, ``--out`` locked."""
    def decorate(function: Callable) -> click.Command:
        for wrap in (locking("out"), fail_cleanly,
                     click.option("--force", is_flag=True,
                                  help="replace an existing --out file"),
                     click.option("--out", "-o", default=None,
                                  type=click.Path(dir_okay=False, path_type=Path),
                                  help=f"the PNG to write [default: RUN_DIR/{default}, redrawn "
                                       "each time]"),
                     click.argument("run_dir", type=click.Path(file_okay=False,
                                                               path_type=Path)),
                     click.command(name=name)):
            function = wrap(function)
        return function

    return decorate


@_figure_command("plot-loss", "loss.png")
def plot_loss(run_dir: Path, out: Path | None, force: bool) -> None:
    """Draw RUN_DIR's training loss and validation log-likelihood (from its loss.csv; also
    of an unfinished run, up to its last checkpoint)."""
    from flowbelief.evaluation.plots import loss_log_figure, save_figure  # torch, matplotlib

    default = out is None
    out = out or run_dir / "loss.png"
    check_outputs([out], force or default, [("the run's loss.csv", run_dir / "loss.csv")])
    save_figure(loss_log_figure(run_dir / "loss.csv", title=str(run_dir)), out)
    click.echo(f"wrote {out}")


@_figure_command("plot-calibration", "calibration.png")
def plot_calibration(run_dir: Path, out: Path | None, force: bool) -> None:
    """Draw RUN_DIR's simulation-based calibration (a rank histogram per dimension, their
    ECDF differences) and TARP expected coverage, from its evaluation.json (written by
    ``flowbelief evaluate RUN_DIR``)."""
    from flowbelief.evaluation.plots import calibration_figure, save_figure  # matplotlib
    from flowbelief.evaluation.scores import Scores
    from flowbelief.files import read_json

    default = out is None
    out = out or run_dir / "calibration.png"
    saved = run_dir / "evaluation.json"
    check_outputs([out], force or default, [("the run's evaluation.json", saved)])
    again = f"run `flowbelief evaluate {run_dir}` first"
    if not saved.is_file():
        raise FlowbeliefCLIError(f"{saved}: no such file; {again}")
    try:
        scores = Scores.from_dict(read_json(saved))
    except ValueError as error:  # unreadable, corrupted, or not a score dict (ScoresError)
        raise FlowbeliefCLIError(f"{error}; {again}") from None
    if scores.sbc is None or scores.tarp is None:
        raise FlowbeliefCLIError(f"{saved} has no SBC / TARP scores (an older evaluation, or "
                                 f"fewer than 10 sampled pairs); {again}")
    save_figure(calibration_figure(scores.sbc, scores.tarp, title=str(run_dir)), out)
    click.echo(f"wrote {out}")


@click.command(name="export")
@click.argument("run_dir", type=click.Path(file_okay=False, path_type=Path))
@click.option("--out", "-o", type=click.Path(dir_okay=False, path_type=Path), required=True,
              help="output prefix: writes OUT.log_prob.pt2, OUT.sample.pt2 and OUT.json (what "
                   "the programs take and give)")
@click.option("--max-steps", type=click.IntRange(min=1), default=64, show_default=True,
              help="recurrent models: the fixed (padded) history width of the programs")
@click.option("--force", is_flag=True, help="replace an existing export at --out (never a "
                                            "file of RUN_DIR)")
@fail_cleanly
@locking("out")
def export_command(run_dir: Path, out: Path, max_steps: int, force: bool) -> None:
    """Export RUN_DIR's flow (log_prob and sample) as torch.export programs for use outside
    flowbelief; OUT.json, written last, holds each program's SHA-256."""
    # here, not at the top: the library imports torch; --help must not
    from flowbelief.export import export_estimator, output_paths
    from flowbelief.runs.estimator import load

    check_outputs(list(output_paths(out).values()), force, run_files(run_dir))
    estimator = load(run_dir)
    click.echo(f"exporting {run_dir} (recurrent models take up to a minute)")
    paths = export_estimator(estimator, out, max_steps=max_steps,
                             progress=lambda line: click.echo(f"  {line}"))
    for name, path in paths.items():
        click.echo(f"wrote {path} ({name})")

"""The ``train`` command: flags to a run configuration (``flowbelief.runs.settings``), then
``flowbelief.runs.pipeline.train_run``."""

from __future__ import annotations

__all__ = ["train"]

import sys
from pathlib import Path
from typing import TYPE_CHECKING

import click

from flowbelief import registry, tasks
from flowbelief.cli.common import SEED, FlowbeliefCLIError, fail_cleanly, locking, threads_option
from flowbelief.models.names import CONDITIONERS, FAMILIES
from flowbelief.presets import presets

if TYPE_CHECKING:  # the annotations' type only: config imports torch, --help must not
    from flowbelief.config import RunConfig


def _list_presets(ctx: click.Context, param: click.Parameter, value: bool) -> None:
    """``--list-presets``: one line per preset, then exit."""
    if not value or ctx.resilient_parsing:
        return
    for name, entry in presets().items():
        click.echo(f"{name:16s} {entry['description']}")
    ctx.exit()


@click.command()
@click.option("--preset", metavar="NAME",
              help="a named recipe (task, model, training); --config, the flags below and "
                   "--set override it (see --list-presets)")
@click.option("--list-presets", is_flag=True, is_eager=True, expose_value=False,
              callback=_list_presets, help="list the presets with one line each and exit")
@click.option("--config", "config_file", type=click.Path(dir_okay=False, path_type=Path),
              help="a TOML run configuration (over --preset); the flags below override it")
@click.option("--data", type=click.Path(dir_okay=False, path_type=Path),
              help="HDF5 trajectories (split by trajectory into train/validation/test)")
@click.option("--task", type=click.Choice(list(tasks.names())),
              help="what to predict [default: history]; trajectory: the next --steps points "
                   "jointly")
@click.option("--model", "model_kind",
              type=click.Choice(list(registry.names())),
              help="the estimator [default: flow]; gap-flow (history task, time unknown) "
                   "mixes a known-time flow over the gap law fitted on the data; ukf and pf "
                   "need simulated data (the true vehicle or system), ekf a simulated "
                   "system's, cv-kalman fits a constant-velocity "
                   "Kalman filter to any data, cv extrapolates the last velocity (with a "
                   "fitted spread)")
@click.option("--conditioner", type=click.Choice(list(CONDITIONERS)),
    help="conditioning network [default: identity for temporal, lstm otherwise]")
@click.option("--family", type=click.Choice(list(FAMILIES)),
              help="flow transform family [default: maf, the paper's]")
@click.option("--window", type=click.IntRange(min=1),
              help="history: use only the last K points (5 = the published Transformer's view)")
@click.option("--known-time", is_flag=True, default=None,
              help="history: the target time is given (predict the state at a requested time)")
@click.option("--horizon", metavar="H|Ss",
              help="history: predict H points ahead (e.g. 3), or S seconds ahead (e.g. 2.5s) "
                   "[1: the next point]")
@click.option("--steps", type=click.IntRange(min=1),
              help="trajectory: how many future points the joint belief covers [12]")
@click.option("--step-seconds", type=click.FloatRange(min=0, min_open=True),
              help="trajectory, irregular data: the target times' spacing (each within "
                   "task.horizon_tolerance) [the next kept points]")
@click.option("--target", "target", metavar="A,B,...",
              help="the columns to predict (states, or observations to forecast) [the data's "
                   "default: x,y for simulated data, else the imported states, else the "
                   "observations]")
@click.option("--inputs", "inputs", type=click.Choice(["derived", "published"]),
              help="what a learned model sees: 'derived' (step deltas, the target relative to "
                   "the last observation, relative time; the default) or 'published' (the "
                   "paper's raw context and absolute target); see model.inputs")
@click.option("--iterations", type=click.IntRange(min=1), help="optimizer steps [3000]")
@click.option("--batch-size", type=click.IntRange(min=1), help="pairs per step [2048]")
@click.option("--lr", type=click.FloatRange(min=0, min_open=True), help="Adam learning rate "
              "[3e-3; the paper's: 1e-3]")
@click.option("--seed", type=SEED, help="fixes everything [0]")
@click.option("--schedule", type=click.Choice(["constant", "cosine"]), help="learning-rate "
              "schedule [cosine; the paper's: constant]")
@click.option("--device", type=click.Choice(["cpu", "cuda"]), help="[cpu]; under torchrun "
              "each process uses cuda:LOCAL_RANK")
@click.option("--streaming", is_flag=True, default=None,
              help="read training batches from the HDF5 file block by block (bounded "
                   "memory, files larger than RAM; see data.cache_blocks)")
@click.option("--set", "settings", multiple=True, metavar="KEY=VALUE",
              help="any configuration key, e.g. --set model.flow.transforms=5 "
                   "--set train.clip_grad=1.0 (repeatable)")
@click.option("--out", "-o", type=click.Path(file_okay=False, path_type=Path), required=True,
              help="the run directory")
@click.option("--resume", is_flag=True, help="continue an interrupted run in --out")
@click.option("--force", is_flag=True,
              help="redo an existing run in --out (trained beside it; the old run is "
                   "replaced only when the new one has finished)")
@click.option("--accept-data-change", is_flag=True,
              help="with --resume: continue on a data file whose fingerprint differs from "
                   "the one the run started on")
@click.option("--tensorboard", is_flag=True, default=None,
              help="also log to RUN_DIR/tensorboard (needs the tensorboard package)")
@click.option("--quiet", "-q", is_flag=True, help="no progress bar")
@threads_option
@fail_cleanly
@locking("out")
def train(preset: str | None, config_file: Path | None, data: Path | None, task: str | None,
          model_kind: str | None, conditioner: str | None, family: str | None,
          window: int | None, known_time: bool | None, horizon: str | None,
          steps: int | None, step_seconds: float | None,
          target: str | None, inputs: str | None, iterations: int | None,
          batch_size: int | None, lr: float | None, seed: int | None, schedule: str | None,
          device: str | None, streaming: bool | None, settings: tuple[str, ...], out: Path,
          resume: bool, force: bool, accept_data_change: bool, tensorboard: bool | None,
          quiet: bool) -> None:
    """Train an estimator and write a run directory (config, weights, loss log, metrics).

    Started by torchrun (torchrun --nproc-per-node N -m flowbelief train ...) it trains one
    model on N processes (data-parallel); rank 0 writes the run directory.
    """
    # here, not at the top: the library imports torch; --help must not
    from flowbelief.runs import distributed
    from flowbelief.runs.pipeline import train_run
    from flowbelief.runs.settings import inputs_table, run_config

    if resume and force:
        raise FlowbeliefCLIError("--resume and --force exclude each other")
    config_path = config_file
    if config_path is None and resume and preset is None and (out / "config.toml").exists():
        config_path = out / "config.toml"  # resume the run as it was configured
    flags = {"data.path": str(data) if data else None, "task.kind": task,
             "model.kind": model_kind, "model.conditioner.kind": conditioner,
             "model.flow.family": family, "task.window": window,
             "task.known_time": known_time, "task.steps": steps,
             "task.step_seconds": step_seconds,
             "model.inputs": None if inputs is None else inputs_table(inputs),
             "train.iterations": iterations,
             "train.batch_size": batch_size, "train.lr": lr, "train.seed": seed,
             "train.schedule": schedule, "train.device": device,
             "data.streaming": streaming, "train.tensorboard": tensorboard}
    config = run_config(preset, config_path, overrides=flags, target=target,
                        settings=settings, horizon=horizon)

    finished = resume and (out / "metrics.json").exists()  # checked, then left as it is
    try:
        try:
            summary = dict(train_run(config, out, resume=resume, force=force,
                                     progress=not quiet,
                                     accept_data_change=accept_data_change))
        except KeyboardInterrupt:
            if not distributed.context(config.train.device).main:
                raise
            click.echo(f"\n{_interrupted(out, force)}", err=True)
            sys.exit(130)
        if distributed.context(config.train.device).main:  # rank 0 alone reports
            _report(summary, config, out, finished)
    finally:
        distributed.shutdown()


def _interrupted(out: Path, force: bool) -> str:
    """What an interrupted ``train`` left in ``out``, and how to go on."""
    if force:
        return (f"interrupted: {out} is as it was (the new run was trained beside it); run "
                "the same command again to redo it")
    if (out / "config.toml").exists():
        return (f"interrupted: {out} holds the unfinished run (its last checkpoint); "
                f"continue it with: flowbelief train --resume --out {out}")
    return "interrupted before the run started; nothing was written"


def _report(summary: dict, config: RunConfig, out: Path, finished: bool) -> None:
    """Print a finished ``train``: the trajectories too short for the task (to stderr), then
    the summary of ``train_run`` (or that the run had finished before)."""
    short = summary.pop("short_trajectories", {}) or {}
    for part, count in short.items():
        if count:
            click.echo(f"warning: {count} {part} trajectories are too short for the "
                       f"{config.task.kind} task (fewer than {config.task.min_points} "
                       "points" + (", or no point at the horizon"
                                   if config.task.seconds_ahead else "")
                       + ") and give no pairs", err=True)
    if finished:
        click.echo(f"{out}: already finished, with these settings on this data "
                   "(nothing to resume; --force retrains it)")
    else:
        click.echo(f"wrote {out}: " + ", ".join(f"{k} {v}" for k, v in summary.items()))

"""The ``flowbelief`` command line: parse, validate, call the library."""

from __future__ import annotations

import sys
from pathlib import Path

import click

from flowbelief import __version__

__all__ = ["main"]


class FlowbeliefCLIError(click.ClickException):
    """A user-facing error: printed as ``Error: ...`` with exit status 1, no traceback."""


def _fail_cleanly(func):  # noqa: ANN001, ANN202 - decorator
    """Turn the library's ValueErrors (bad data, bad options) into clean CLI errors."""
    import functools

    @functools.wraps(func)
    def wrapper(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        try:
            return func(*args, **kwargs)
        except (ValueError, FileNotFoundError, FileExistsError, KeyError,
                RuntimeError) as error:
            message = error.args[0] if error.args else str(error)
            raise FlowbeliefCLIError(str(message)) from None

    return wrapper


@click.group(context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.version_option(__version__, prog_name="flowbelief")
def main() -> None:
    """Learn beliefs (distributions over a vehicle's state given its observation history)
    with conditional normalizing flows, and score them against classical filters."""


# --- simulate --------------------------------------------------------------------------------
def _vehicle_options(func):  # noqa: ANN001, ANN202 - decorator
    from flowbelief.dynamics import VehicleConfig

    defaults = VehicleConfig()
    helps = {
        "dt": "time step (s)",
        "horizon": "trajectory length (s)",
        "wheel_base": "wheel base L (m)",
        "x0": "initial x (m)", "y0": "initial y (m)", "theta0": "initial heading (rad)",
        "v0": "initial speed (m/s)", "phi0": "initial steering angle (rad)",
        "sigma_v": "speed noise std per step (m/s)",
        "sigma_phi": "steering noise std per step (rad) [unimodal 0.0025, bimodal 0.001]",
        "c1": "steering amplitude c1", "c2": "steering frequency c2 (1/s)",
        "switch_time": "bimodal: time (s) after which the branch psi is frozen",
        "obs_sigma": "observation noise std (m)",
    }
    for name in reversed(list(helps)):
        default = getattr(defaults, name)
        func = click.option(
            f"--{name.replace('_', '-')}", name, type=float, default=None,
            help=f"{helps[name]}; default {default}" if name != "sigma_phi" else helps[name],
        )(func)
    return func


@main.command()
@click.argument("scenario", type=click.Choice(["unimodal", "bimodal"]))
@click.option("--trajectories", "-n", type=click.IntRange(min=1), default=100_000,
              show_default=True, help="number of trajectories")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True,
              help="random seed (the same seed gives the same bits)")
@click.option("--out", "-o", type=click.Path(dir_okay=False, path_type=Path), required=True,
              help="output HDF5 file")
@click.option("--keep-prob", type=click.FloatRange(0, 1, min_open=True), default=0.1,
              show_default=True, help="probability that each state is kept")
@click.option("--no-noise", is_flag=True,
              help="noise-free dynamics and observations (the nominal trajectory)")
@click.option("--variant", type=click.Choice(["published", "paper-text"]), default="published",
              show_default=True,
              help="published code's model, or the paper text's (continuous psi ~ U[-1, 1], "
                   "theta' = theta + dt v phi)")
@click.option("--format", "layout", type=click.Choice(["flowbelief", "published"]),
              default="flowbelief", show_default=True,
              help="flowbelief's layout (states, observations, configuration) or the published "
                   "one (position (2, N), time (N,))")
@click.option("--published-positions", type=click.Choice(["true", "observed"]), default="true",
              show_default=True, help="with --format published: which positions to write")
@click.option("--plot", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="also draw the dataset (points coloured by time) to this PNG")
@click.option("--part", default=None, metavar="I/N",
              help="make only part I (1-based) of N of the blocks of 10,000 trajectories, "
                   "for N processes or machines; join the files with 'flowbelief merge'")
@click.option("--workers", type=click.IntRange(min=1), default=1, show_default=True,
              help="simulate blocks in this many processes (the same bits)")
@click.option("--force", is_flag=True, help="overwrite an existing output file")
@_vehicle_options
@_fail_cleanly
def simulate(scenario: str, trajectories: int, seed: int, out: Path, keep_prob: float,
             no_noise: bool, variant: str, layout: str, published_positions: str,
             part: str | None, workers: int, plot: Path | None, force: bool,
             **vehicle: float | None) -> None:
    """Simulate SCENARIO (unimodal or bimodal) vehicle trajectories and write them to HDF5.

    The flowbelief layout is written block by block (10,000 trajectories in memory at a
    time), so any number of trajectories fits; the bits do not depend on --part.
    """
    from tqdm import tqdm

    from flowbelief import datasets
    from flowbelief.dynamics import CHUNK, VehicleConfig, part_blocks, simulate_file
    from flowbelief.dynamics import simulate as run_simulation

    piece = (0, 1)
    if part is not None:
        index, sep, count = part.partition("/")
        if not (sep and index.isdigit() and count.isdigit()
                and 1 <= int(index) <= int(count)):
            raise FlowbeliefCLIError(f"--part takes I/N with 1 <= I <= N, got {part!r}")
        piece = (int(index) - 1, int(count))
        if layout == "published":
            raise FlowbeliefCLIError("--part writes the flowbelief layout only")
    for path in (out, plot):
        if path is not None and path.exists() and not force:
            raise FlowbeliefCLIError(f"{path} exists; pass --force to overwrite it")
    overrides = {k: v for k, v in vehicle.items() if v is not None}
    config = VehicleConfig.for_scenario(scenario, variant=variant, keep_prob=keep_prob,
                                        **overrides)
    if no_noise:
        config = config.noise_free()
    blocks = part_blocks(trajectories, *piece)
    total = min(trajectories, blocks.stop * CHUNK) - blocks.start * CHUNK
    with tqdm(total=total, unit="traj", desc=f"simulate {scenario}",
              disable=None, file=sys.stderr) as bar:
        if layout == "published":
            dataset = run_simulation(config, trajectories, seed=seed, progress=bar.update)
            datasets.save_published(dataset, out, positions=published_positions)
        else:
            simulate_file(config, trajectories, out, seed=seed, part=piece,
                          progress=bar.update, workers=workers)
    if layout == "published":
        click.echo(f"wrote {out}: {dataset.summary()}")
    else:
        with datasets.TrajectoryFile(out) as written:
            points, count = written.num_points, len(written)
        what = (f" (part {piece[0] + 1} of {piece[1]}: blocks {blocks.start} to "
                f"{blocks.stop - 1})" if piece[1] > 1 else "")
        click.echo(f"wrote {out}: {count} trajectories, {points} points{what}")
    if plot is not None:
        dataset = datasets.load(out)
        from flowbelief.plots import dataset_figure, save_figure

        save_figure(dataset_figure(dataset, title=f"{scenario} dataset"), plot)
        click.echo(f"wrote {plot}")


@main.command()
@click.argument("parts", nargs=-1, required=True,
                type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("--out", "-o", type=click.Path(dir_okay=False, path_type=Path), required=True,
              help="the joined HDF5 file (the one a single 'simulate' writes)")
@click.option("--force", is_flag=True, help="overwrite an existing output file")
@_fail_cleanly
def merge(parts: tuple[Path, ...], out: Path, force: bool) -> None:
    """Join the PARTS written by 'flowbelief simulate --part I/N' into one file (block by
    block, in bounded memory)."""
    from flowbelief import datasets
    from flowbelief.dynamics import merge_parts

    if out.exists() and not force:
        raise FlowbeliefCLIError(f"{out} exists; pass --force to overwrite it")
    merge_parts(list(parts), out)
    with datasets.TrajectoryFile(out) as written:
        click.echo(f"wrote {out}: {len(written)} trajectories, {written.num_points} points")


# --- train -----------------------------------------------------------------------------------
def _parse_value(text: str) -> object:
    import tomllib

    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def _set_path(values: dict, dotted: str, value: object) -> None:
    *parents, last = dotted.split(".")
    node = values
    for key in parents:
        node = node.setdefault(key, {})
        if not isinstance(node, dict):
            raise FlowbeliefCLIError(f"--set {dotted}: {key} is not a table")
    node[last] = value


@main.command()
@click.option("--config", "config_file", type=click.Path(dir_okay=False, path_type=Path),
              help="a TOML run configuration; the flags below override it")
@click.option("--data", type=click.Path(dir_okay=False, path_type=Path),
              help="HDF5 trajectories (split by trajectory into train/validation/test)")
@click.option("--task", type=click.Choice(["temporal", "history", "filter"]),
              help="what to predict [default: history]")
@click.option("--model", "model_kind", type=click.Choice(["flow", "mdn", "cvae", "ukf", "pf"]),
              help="the estimator [default: flow]")
@click.option("--conditioner", type=click.Choice(
    ["identity", "mlp", "rnn", "gru", "lstm", "transformer", "transformer-encdec"]),
    help="conditioning network [default: identity for temporal, lstm otherwise]")
@click.option("--family", type=click.Choice(["maf", "nsf", "unaf"]),
              help="flow transform family [default: maf, the paper's]")
@click.option("--window", type=click.IntRange(min=1),
              help="history: use only the last K points (5 = the published Transformer's view)")
@click.option("--known-time", is_flag=True, default=None,
              help="history: the target time is given (predict the state at a requested time)")
@click.option("--iterations", type=click.IntRange(min=1), help="optimizer steps [3000]")
@click.option("--batch-size", type=click.IntRange(min=1), help="pairs per step [2048]")
@click.option("--lr", type=click.FloatRange(min=0, min_open=True), help="Adam learning rate "
              "[1e-3]")
@click.option("--seed", type=click.IntRange(min=0), help="fixes everything [0]")
@click.option("--schedule", type=click.Choice(["constant", "cosine"]), help="learning-rate "
              "schedule [constant]")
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
@click.option("--force", is_flag=True, help="delete and redo an existing run in --out")
@click.option("--quiet", "-q", is_flag=True, help="no progress bar")
@_fail_cleanly
def train(config_file: Path | None, data: Path | None, task: str | None,
          model_kind: str | None, conditioner: str | None, family: str | None,
          window: int | None, known_time: bool | None, iterations: int | None,
          batch_size: int | None, lr: float | None, seed: int | None, schedule: str | None,
          device: str | None, streaming: bool | None, settings: tuple[str, ...], out: Path,
          resume: bool, force: bool, quiet: bool) -> None:
    """Train an estimator and write a run directory (config, weights, loss log, metrics).

    Started by torchrun (torchrun --nproc-per-node N -m flowbelief train ...) it trains one
    model on N processes (data-parallel); rank 0 writes the run directory.
    """
    import tomllib

    from flowbelief.config import RunConfig, merge
    from flowbelief.pipeline import train_run

    if resume and force:
        raise FlowbeliefCLIError("--resume and --force exclude each other")
    values: dict = {}
    if config_file is not None:
        if not config_file.exists():
            raise FlowbeliefCLIError(f"{config_file}: no such configuration file")
        try:
            values = tomllib.loads(config_file.read_text())
        except tomllib.TOMLDecodeError as error:
            raise FlowbeliefCLIError(f"{config_file}: not valid TOML ({error})") from None
    elif resume and (out / "config.toml").exists():
        values = tomllib.loads((out / "config.toml").read_text())
    flags: dict = {}
    pairs = {"data.path": str(data) if data else None, "task.kind": task,
             "model.kind": model_kind, "model.conditioner.kind": conditioner,
             "model.flow.family": family, "task.window": window,
             "task.known_time": known_time, "train.iterations": iterations,
             "train.batch_size": batch_size, "train.lr": lr, "train.seed": seed,
             "train.schedule": schedule, "train.device": device,
             "data.streaming": streaming}
    for key, value in pairs.items():
        if value is not None:
            _set_path(flags, key, value)
    for item in settings:
        key, sep, text = item.partition("=")
        if not sep or not key:
            raise FlowbeliefCLIError(f"--set takes KEY=VALUE, got {item!r}")
        _set_path(flags, key.strip(), _parse_value(text.strip()))
    values = merge(values, flags)
    kind = values.get("task", {}).get("kind", "history")
    conditioner_table = values.setdefault("model", {}).setdefault("conditioner", {})
    conditioner_table.setdefault("kind", "identity" if kind == "temporal" else "lstm")
    config = RunConfig.from_dict(values)
    from flowbelief import distributed

    try:
        summary = train_run(config, out, resume=resume, force=force, progress=not quiet)
        if distributed.context(config.train.device).main:
            click.echo(f"wrote {out}: " + ", ".join(f"{k} {v}" for k, v in summary.items()))
    finally:
        distributed.shutdown()


# --- evaluate --------------------------------------------------------------------------------
@main.command()
@click.argument("run_dir", type=click.Path(file_okay=False, path_type=Path))
@click.option("--data", type=click.Path(dir_okay=False, path_type=Path),
              help="trajectories to score on [default: the run's own file, test split]")
@click.option("--split", type=click.Choice(["test", "val", "train", "all"]), default="test",
              show_default=True, help="with the run's own data file: which part to score")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True,
              help="seed of the Monte-Carlo parts (coverage samples, KL draws)")
@click.option("--kl-draws", type=click.IntRange(min=1), default=10, show_default=True,
              help="temporal task: repeated KL estimates")
@click.option("--coverage-contexts", type=click.IntRange(min=1), default=2000,
              show_default=True, help="held-out pairs used for HPD coverage")
@click.option("--json", "as_json", is_flag=True, help="print one JSON object")
@_fail_cleanly
def evaluate(run_dir: Path, data: Path | None, split: str, seed: int, kl_draws: int,
             coverage_contexts: int, as_json: bool) -> None:
    """Score RUN_DIR on held-out data (also written to RUN_DIR/evaluation.json)."""
    import json

    from flowbelief.pipeline import evaluate_run

    result = evaluate_run(run_dir, data, split=split, seed=seed, kl_draws=kl_draws,
                          coverage_contexts=coverage_contexts)
    if as_json:
        click.echo(json.dumps(result, sort_keys=True))
        return
    bound = " (a lower bound)" if result["log_likelihood_is_bound"] else ""
    rows = [
        ("data", result["data"]),
        ("model", f"{result['model']} / {result['conditioner']} on the {result['task']} task"),
        ("targets scored", f"{result['n']}"),
        (f"log-likelihood, standardized{bound}",
         f"{result['log_likelihood_std']:.4f} +- {result['log_likelihood_std_se']:.4f}"),
        (f"log-likelihood, physical (nats){bound}",
         f"{result['log_likelihood']:.4f} +- {result['log_likelihood_se']:.4f}"),
    ]
    rows += [(f"HPD coverage at {k} (nominal)", f"{v:.3f}")
             for k, v in result["coverage"].items()]
    if "kl_t13_mean" in result:
        rows += [("KL at t = 13 s (mean +- std over draws)",
                  f"{result['kl_t13_mean']:.4f} +- {result['kl_t13_std']:.4f}"),
                 ("KL noise floor (data vs data)",
                  f"{result['kl_noise_floor_mean']:.4f} +- {result['kl_noise_floor_std']:.4f}"),
                 ("log-likelihood at t = 13 s, physical",
                  f"{result['log_likelihood_t13']:.4f} +- {result['log_likelihood_t13_se']:.4f}")]
    width = max(len(k) for k, _ in rows)
    for key, value in rows:
        click.echo(f"{key:<{width}}  {value}")


# --- reproduce -------------------------------------------------------------------------------
@main.command()
@click.option("--quick", "profile", flag_value="quick", default=True,
              help="reduced settings, about 15 minutes on 2 CPU cores (default)")
@click.option("--full", "profile", flag_value="full",
              help="the paper's settings (100,000 trajectories, 3,000 / 10,000 iterations)")
@click.option("--profile", "profile", help="another profile: 'tiny' (seconds, for tests) or a "
              "TOML file")
@click.option("--out", "-o", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="output directory [default: results/PROFILE]")
@click.option("--force", is_flag=True, help="redo everything instead of reusing finished runs")
@click.option("--quiet", "-q", is_flag=True, help="no progress bars")
@_fail_cleanly
def reproduce(profile: str, out: Path | None, force: bool, quiet: bool) -> None:
    """Reproduce the paper's tables and figures from nothing: simulate, train every model,
    score all on held-out data, draw the figures, write DIR/report.md and DIR/metrics.json.

    Re-running skips finished steps; an interrupted run continues where it stopped."""
    from flowbelief.experiments import reproduce as run_reproduce

    out = out or Path("results") / Path(profile).stem
    metrics = run_reproduce(profile, out, force=force, progress=not quiet)
    click.echo(f"wrote {out / 'report.md'} and {out / 'metrics.json'} "
               f"({metrics['elapsed_s']:.0f} s)")


# --- predict ---------------------------------------------------------------------------------
def _read_history(path: Path, observation_dim: int) -> tuple:
    import numpy as np

    if not path.exists():
        raise FlowbeliefCLIError(f"{path}: no such file")
    lines = [ln for ln in path.read_text().splitlines() if ln.strip()]
    if not lines:
        raise FlowbeliefCLIError(f"{path}: the history is empty")
    header = [h.strip() for h in lines[0].split(",")]
    expected = 1 + observation_dim
    if len(header) != expected or header[0] != "time":
        names = ["time"] + [f"obs_{i}" for i in "xyzuvw"[:observation_dim]]
        raise FlowbeliefCLIError(f"{path}: expected a header with {expected} columns "
                                 f"({', '.join(names)}), got {header}")
    rows = []
    for number, line in enumerate(lines[1:], 2):
        cells = line.split(",")
        if len(cells) != expected:
            raise FlowbeliefCLIError(f"{path}, line {number}: {len(cells)} columns, expected "
                                     f"{expected}")
        try:
            rows.append([float(c) for c in cells])
        except ValueError:
            raise FlowbeliefCLIError(f"{path}, line {number}: not a number in {line!r}"
                                     ) from None
    if not rows:
        raise FlowbeliefCLIError(f"{path}: the history is empty (a header only)")
    table = np.array(rows)
    return table[:, 0], table[:, 1:]


@main.command()
@click.argument("run_dir", type=click.Path(file_okay=False, path_type=Path))
@click.option("--history", type=click.Path(dir_okay=False, path_type=Path),
              help="CSV with columns time,obs_x,obs_y (history and filter models)")
@click.option("--at", type=float, default=None,
              help="the target time (models trained with --known-time; the temporal task's t)")
@click.option("--plot", type=click.Path(dir_okay=False, path_type=Path),
              help="draw the HPD regions over the observations to this PNG")
@click.option("--samples", type=click.IntRange(min=1), default=None,
              help="also draw N samples from the belief (with --out)")
@click.option("--out", "-o", type=click.Path(dir_okay=False, path_type=Path),
              help="CSV file for the samples")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True)
@_fail_cleanly
def predict(run_dir: Path, history: Path | None, at: float | None, plot: Path | None,
            samples: int | None, out: Path | None, seed: int) -> None:
    """Print the belief of RUN_DIR's model for one history: mean, covariance, modes and the
    areas of its highest-density regions."""
    import numpy as np

    from flowbelief.estimators import load

    if (samples is None) != (out is None):
        raise FlowbeliefCLIError("--samples and --out go together")
    estimator = load(run_dir)
    if estimator.task.kind == "temporal":
        if at is None:
            raise FlowbeliefCLIError("a temporal model needs --at T (the time to predict)")
        belief = estimator.belief(at, seed=seed)
        times = observations = None
    else:
        if history is None:
            raise FlowbeliefCLIError("this model needs --history FILE.csv")
        times, observations = _read_history(history, estimator.observation_dim)
        belief = estimator.belief(times, observations, at=at, seed=seed)
    mean, cov = belief.mean.numpy(), belief.cov.numpy()
    click.echo(f"mean: {np.array2string(mean, precision=3)}")
    click.echo(f"covariance:\n{np.array2string(cov, precision=4)}")
    if belief.dim == 2:
        xlim, ylim = belief.bounds()
        for rank, (x, y, logp) in enumerate(belief.modes(xlim, ylim), 1):
            click.echo(f"mode {rank}: ({x:.3f}, {y:.3f}), log-density {logp:.3f}")
        for p in (0.68, 0.95, 0.997):
            click.echo(f"HPD region {p}: area {belief.hpd_area(p, xlim, ylim):.3f} m^2")
    if plot is not None:
        import matplotlib.pyplot as plt

        from flowbelief.plots import plot_hpd, save_figure

        fig, ax = plt.subplots(figsize=(6, 5))
        if observations is not None:
            ax.plot(observations[:, 0], observations[:, 1], "k.", label="observations")
        plot_hpd(ax, belief, color="C3")
        ax.legend(fontsize=8) if observations is not None else None
        save_figure(fig, plot)
        click.echo(f"wrote {plot}")
    if samples is not None:
        from flowbelief.datasets import atomic_path

        draws = belief.sample(samples, seed=seed).numpy()
        names = ",".join(f"x{i}" for i in range(draws.shape[1]))
        with atomic_path(out) as tmp:
            np.savetxt(tmp, draws, delimiter=",", header=names, comments="")
        click.echo(f"wrote {samples} samples to {out}")


# --- export ----------------------------------------------------------------------------------
@main.command(name="export")
@click.argument("run_dir", type=click.Path(file_okay=False, path_type=Path))
@click.option("--out", "-o", type=click.Path(dir_okay=False, path_type=Path), required=True,
              help="output prefix: writes OUT.log_prob.pt2 and OUT.sample.pt2")
@click.option("--max-steps", type=click.IntRange(min=1), default=64, show_default=True,
              help="recurrent models: the fixed (padded) history width of the programs")
@_fail_cleanly
def export_command(run_dir: Path, out: Path, max_steps: int) -> None:
    """Export RUN_DIR's flow (log_prob and sample) as torch.export programs for use outside
    flowbelief."""
    from flowbelief.estimators import load
    from flowbelief.export import export_estimator

    for name, path in export_estimator(load(run_dir), out, max_steps=max_steps).items():
        click.echo(f"wrote {path} ({name})")


if __name__ == "__main__":
    main()

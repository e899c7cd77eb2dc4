"""The ``flowbelief`` command line: parse, validate, call the library."""

from __future__ import annotations

__all__ = ["main"]

import sys
from pathlib import Path

import click

from flowbelief import __version__, registry
from flowbelief.limits import MAX_DRAWS, MAX_SEED


class FlowbeliefCLIError(click.ClickException):
    """A user-facing error: printed as ``Error: ...`` with exit status 1, no traceback."""


class _Integer(click.IntRange):
    """An integer option in a stated range, written in digits ('1e23' or '10^23' is "not a
    valid integer"; one beyond the range names the option and the range)."""

    name = "integer"


_SEED = _Integer(0, MAX_SEED)


def _fail_cleanly(func):  # noqa: ANN001, ANN202 - decorator
    """Turn the library's ValueErrors (bad data, bad options) into clean CLI errors."""
    import functools

    @functools.wraps(func)
    def wrapper(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        try:
            return func(*args, **kwargs)
        except (ValueError, FileNotFoundError, FileExistsError, KeyError,
                RuntimeError, OSError) as error:
            raise FlowbeliefCLIError(_message(error)) from None
        except MemoryError as error:
            raise FlowbeliefCLIError(f"out of memory ({error or 'the request is too large'})"
                                     ) from None

    return wrapper


def _message(error: BaseException) -> str:
    """One line for an error: its message; for an operating-system error the path and the
    cause (no space left, read-only, permission)."""
    from flowbelief.errors import OutputError, write_reason

    if isinstance(error, OSError) and not isinstance(error, OutputError | FileNotFoundError
                                                     | FileExistsError):
        where = getattr(error, "filename", None)
        return f"{where + ': ' if where else ''}{write_reason(error)}"
    message = error.args[0] if error.args else str(error)
    return str(message)


def _hdf5_writer(func):  # noqa: ANN001, ANN202 - decorator
    """For commands that write HDF5: while the command runs, a failed write (a full disk)
    ends the process at once with its error line (see
    ``flowbelief.data.hdf5.on_failed_write``); the handler is removed when it returns."""
    import functools

    @functools.wraps(func)
    def wrapper(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        import os

        from flowbelief.data.hdf5 import on_failed_write
        from flowbelief.locks import release_all

        def end(error: OSError) -> None:
            release_all()
            click.echo(f"Error: {error}", err=True)
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(1)

        on_failed_write(end)
        try:
            return func(*args, **kwargs)
        finally:
            on_failed_write(None)

    return wrapper


def _locking(*names: str):  # noqa: ANN202 - decorator
    """Hold an exclusive lock (``flowbelief.locks``) on the paths in the named arguments for
    the whole command: a second command writing one of them is refused ("in use by process
    N"). Under torchrun only rank 0 (the writer) locks."""
    import functools
    import os

    def decorate(func):  # noqa: ANN001, ANN202
        @functools.wraps(func)
        def wrapper(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
            from contextlib import ExitStack

            from flowbelief.locks import exclusive

            with ExitStack() as stack:
                if os.environ.get("RANK", "0") == "0":
                    for name in names:
                        if kwargs.get(name) is not None:
                            stack.enter_context(exclusive(kwargs[name]))
                return func(*args, **kwargs)

        return wrapper

    return decorate


@click.group(context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.version_option(__version__, prog_name="flowbelief")
def main() -> None:
    """Learn beliefs (distributions over a vehicle's state given its observation history)
    with conditional normalizing flows, and score them against classical filters."""
    import warnings

    shown = warnings.showwarning

    def show(message, category, filename, lineno, file=None, line=None):  # noqa: ANN001, ANN202
        if category.__module__.startswith("flowbelief"):  # ours: one clean line
            click.echo(f"Warning: {message}", err=True)
        else:
            shown(message, category, filename, lineno, file, line)

    warnings.showwarning = show


# --- simulate --------------------------------------------------------------------------------
def _vehicle_options(func):  # noqa: ANN001, ANN202 - decorator
    from flowbelief.vehicle.simulator import VehicleConfig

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
@click.option("--seed", type=_SEED, default=0, show_default=True,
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
@_hdf5_writer
@_locking("out", "plot")
def simulate(scenario: str, trajectories: int, seed: int, out: Path, keep_prob: float,
             no_noise: bool, variant: str, layout: str, published_positions: str,
             part: str | None, workers: int, plot: Path | None, force: bool,
             **vehicle: float | None) -> None:
    """Simulate SCENARIO (unimodal or bimodal) vehicle trajectories and write them to HDF5.

    The flowbelief layout is written block by block (10,000 trajectories in memory at a
    time), so any number of trajectories fits; the bits do not depend on --part.
    """
    from tqdm import tqdm

    from flowbelief.data import hdf5 as datasets
    from flowbelief.data.published import save_published
    from flowbelief.vehicle.simulator import VehicleConfig, block_size, part_blocks, simulate_file
    from flowbelief.vehicle.simulator import simulate as run_simulation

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
    blocks = part_blocks(trajectories, *piece, config)
    size = block_size(config)
    total = min(trajectories, blocks.stop * size) - blocks.start * size
    with tqdm(total=total, unit="traj", desc=f"simulate {scenario}",
              disable=None, file=sys.stderr) as bar:
        if layout == "published":
            dataset = run_simulation(config, trajectories, seed=seed, progress=bar.update)
            save_published(dataset, out, positions=published_positions)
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
        from flowbelief.evaluation.plots import dataset_figure, save_figure

        save_figure(dataset_figure(dataset, title=f"{scenario} dataset"), plot)
        click.echo(f"wrote {plot}")


@main.command()
@click.argument("parts", nargs=-1, required=True,
                type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("--out", "-o", type=click.Path(dir_okay=False, path_type=Path), required=True,
              help="the joined HDF5 file (the one a single 'simulate' writes)")
@click.option("--force", is_flag=True, help="overwrite an existing output file")
@_fail_cleanly
@_hdf5_writer
@_locking("out")
def merge(parts: tuple[Path, ...], out: Path, force: bool) -> None:
    """Join the PARTS written by 'flowbelief simulate --part I/N' into one file (block by
    block, in bounded memory)."""
    from flowbelief.data import hdf5 as datasets
    from flowbelief.vehicle.simulator import merge_parts

    _check_outputs([out], force, [(f"part {i}", part) for i, part in enumerate(parts, 1)])
    merge_parts(list(parts), out)
    with datasets.TrajectoryFile(out) as written:
        click.echo(f"wrote {out}: {len(written)} trajectories, {written.num_points} points")


# --- import ----------------------------------------------------------------------------------
def _names(text: str | None, option: str) -> tuple[str, ...]:
    if text is None:
        return ()
    names = tuple(n.strip() for n in text.split(","))
    if not all(names):
        raise FlowbeliefCLIError(f"{option} takes comma-separated column names, got {text!r}")
    return names


@main.command(name="import")
@click.argument("files", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--out", "-o", type=click.Path(path_type=Path), required=True,
              help="output HDF5 file (flowbelief's format: train, evaluate, predict read it); "
                   "with --format eth-ucy a folder, for one SCENE-SPLIT.h5 file per split")
@click.option("--id-col", default="id", show_default=True,
              help="the trajectory id column (text or numbers)")
@click.option("--no-id", is_flag=True, help="no id column: each file is one trajectory")
@click.option("--time-col", default="time", show_default=True,
              help="the time column (numbers, e.g. seconds; increasing within a trajectory)")
@click.option("--obs-cols", default=None, metavar="A,B,...",
              help="the observation columns, comma-separated (any number) [required, except "
                   "with --format eth-ucy]")
@click.option("--state-cols", default=None, metavar="A,B,...",
              help="the true-state columns, if known [default: none; the target is then the "
                   "next observation]")
@click.option("--format", "table_format", type=click.Choice(["csv", "parquet", "eth-ucy"]),
              default=None,
              help="[default: from the extension: .csv/.tsv/.txt (optionally .gz), "
                   ".parquet/.pq]; eth-ucy: the ETH/UCY pedestrian benchmark's release (FILES "
                   "is its root or one scene folder)")
@click.option("--delimiter", default=None, help="CSV field separator [default: ',', tab for "
              ".tsv]")
@click.option("--min-length", type=click.IntRange(min=1), default=2, show_default=True,
              help="skip (and report) trajectories with fewer points")
@click.option("--sort", is_flag=True, help="sort each trajectory's rows by time (default: "
              "refuse rows out of time order)")
@click.option("--relative-time", is_flag=True,
              help="start every trajectory at time 0 (done anyway, with a note, where float32 "
                   "cannot resolve the times' steps: clock times such as ISO 8601 date-times "
                   "or seconds since 1970)")
@click.option("--scenes", default=None, metavar="A,B,...",
              help="--format eth-ucy: the scenes to import (of eth, hotel, univ, zara1, zara2) "
                   "[default: every scene folder the root has]")
@click.option("--force", is_flag=True, help="overwrite an existing output file (files, with "
              "--format eth-ucy)")
@_fail_cleanly
@_hdf5_writer
@_locking("out")
def import_command(files: tuple[Path, ...], out: Path, id_col: str, no_id: bool,
                   time_col: str, obs_cols: str | None, state_cols: str | None,
                   table_format: str | None, delimiter: str | None, min_length: int, sort: bool,
                   relative_time: bool, scenes: str | None, force: bool) -> None:
    """Import trajectories from FILES (CSV or Parquet, one row per observation) into one
    HDF5 dataset, or the ETH/UCY pedestrian benchmark's release (--format eth-ucy) into one
    per split.

    Columns are mapped by name: the trajectory id, the time, the observations and,
    optionally, the true states. Bad values (not numbers, missing, NaN, infinite), unknown
    columns and times that repeat or go backwards are refused with the file, line and column;
    trajectories shorter than --min-length are skipped and reported.

    Several files must have the same columns (in any order; a file with other columns is
    refused) and make one dataset, their trajectories in file order. Ids are kept as they are
    while no id occurs in two files; if one does, every trajectory is named FILE:ID (FILE the
    file's name, or its path as given where two files share a name). With --no-id each file
    is one trajectory, named FILE.

    Times whose steps float32 (the models' precision) cannot resolve, such as ISO 8601
    date-times or seconds since 1970, are imported relative (each trajectory starts at 0),
    and a line says so; a trajectory too long for float32 even then is refused.

    With --format eth-ucy, FILES is one folder: the ETH/UCY release's root
    (ROOT/SCENE/{train,val,test}/*.txt, rows 'frame ped_id x y') or one scene folder; --out
    is a folder that gets SCENE-SPLIT.h5 (e.g. eth-train.h5) for every split of every scene
    (--scenes to choose). Observations px, py (metres), times in seconds (frame / 25); a
    pedestrian is split into separate trajectories where its frames skip a step.
    """
    import warnings

    from flowbelief.data import hdf5 as datasets
    from flowbelief.data.importers import ImportConfig, describe, read_trajectories

    ctx = click.get_current_context()
    if table_format == "eth-ucy":
        _import_eth_ucy(ctx, files, out, scenes, force)
        return
    for name, value in (("files", files), ("out", (out,))):
        for path in value:  # as click.Path(dir_okay=False) refused them before eth-ucy
            if path.is_dir():
                raise click.BadParameter(f"File {str(path)!r} is a directory.", ctx=ctx,
                                         param=_parameter(ctx, name))
    if obs_cols is None:
        raise click.MissingParameter(ctx=ctx, param=_parameter(ctx, "obs_cols"))
    if scenes is not None:
        raise FlowbeliefCLIError("--scenes is for --format eth-ucy")
    if out.exists() and not force:
        raise FlowbeliefCLIError(f"{out} exists; pass --force to overwrite it")
    for file in files:
        if out.resolve() == file.resolve():
            raise FlowbeliefCLIError(f"--out {out} is an input file")
    config = ImportConfig(obs_cols=_names(obs_cols, "--obs-cols"),
                          state_cols=_names(state_cols, "--state-cols"),
                          id_col=None if no_id else id_col.strip(), time_col=time_col.strip(),
                          format=table_format, delimiter=delimiter, min_length=min_length,
                          sort=sort, relative_time=relative_time)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        dataset = read_trajectories(files[0] if len(files) == 1 else list(files), config)
    for line in describe(dataset):
        click.echo(line)
    for warning in caught:
        click.echo(f"warning: {warning.message}", err=True)
    datasets.save(dataset, out)
    click.echo(f"wrote {out}: {dataset.summary()}")


def _parameter(ctx: click.Context, name: str) -> click.Parameter:
    return next(p for p in ctx.command.params if p.name == name)


# the import options of CSV and Parquet tables, refused with --format eth-ucy
_TABLE_OPTIONS = ("id_col", "no_id", "time_col", "obs_cols", "state_cols", "delimiter",
                  "min_length", "sort", "relative_time")


def _import_eth_ucy(ctx: click.Context, files: tuple[Path, ...], out: Path,
                    scenes: str | None, force: bool) -> None:
    """``import --format eth-ucy``: every split of the chosen scenes to OUT/SCENE-SPLIT.h5,
    everything read and checked before anything is written."""
    from click.core import ParameterSource

    from flowbelief.data import eth_ucy
    from flowbelief.data import hdf5 as datasets

    given = [_parameter(ctx, n).opts[-1] for n in _TABLE_OPTIONS
             if ctx.get_parameter_source(n) not in (None, ParameterSource.DEFAULT)]
    if given:
        raise FlowbeliefCLIError(f"{', '.join(given)}: for CSV and Parquet tables, not for "
                                 "--format eth-ucy (its files have fixed columns)")
    if len(files) != 1:
        raise FlowbeliefCLIError(f"--format eth-ucy takes one folder (the release's root or "
                                 f"one scene folder), got {len(files)} paths")
    path = files[0]
    if not path.is_dir():
        raise FlowbeliefCLIError(f"{path}: no such folder" if not path.exists() else
                                 f"{path}: not a folder; --format eth-ucy takes the release's "
                                 "root or one scene folder")
    if out.exists() and not out.is_dir():
        raise FlowbeliefCLIError(f"--out {out} is a file; with --format eth-ucy it names a "
                                 "folder (for SCENE-SPLIT.h5 files)")
    wanted: tuple[str, ...] = ()
    if scenes is not None:
        wanted = tuple(s.strip() for s in scenes.split(","))
        if not all(wanted):
            raise FlowbeliefCLIError(f"--scenes takes comma-separated scene names, got "
                                     f"{scenes!r}")
        twice = sorted({s for s in wanted if wanted.count(s) > 1})
        if twice:
            raise FlowbeliefCLIError(f"--scenes names {', '.join(twice)} more than once")
    if any((path / split).is_dir() for split in eth_ucy.SPLITS):  # one scene folder
        if wanted and wanted != (path.name,):
            raise FlowbeliefCLIError(f"{path} is the scene folder of {path.name!r}; --scenes "
                                     f"{scenes} names other scenes (give the release's root "
                                     "for those)")
        folders = {path.name: path}
    else:
        unknown = [s for s in wanted if s not in eth_ucy.SCENES]
        if unknown:
            raise FlowbeliefCLIError(f"--scenes: unknown scene {', '.join(map(repr, unknown))}"
                                     f"; the scenes are {', '.join(eth_ucy.SCENES)}")
        available = eth_ucy.available_scenes(path)
        missing = [s for s in wanted if s not in available]
        if missing:
            raise FlowbeliefCLIError(
                f"{path}: no scene folder {', '.join(map(repr, missing))} (scene folders "
                f"there: {', '.join(available) if available else 'none'})")
        if not available:
            raise FlowbeliefCLIError(
                f"{path}: neither the ETH/UCY release's root (no scene folder "
                f"{', '.join(eth_ucy.SCENES)} in it) nor a scene folder (no "
                f"{', '.join(eth_ucy.SPLITS)} folder in it)")
        folders = {s: path / s for s in wanted or available}
    targets = {(scene, split): out / f"{scene}-{split}.h5" for scene in folders
               for split in eth_ucy.SPLITS}
    existing = [t for t in targets.values() if t.exists()]
    if existing and not force:
        more = f" (and {len(existing) - 1} more of the outputs)" if len(existing) > 1 else ""
        raise FlowbeliefCLIError(f"{existing[0]} exists{more}; pass --force to overwrite")
    read = {scene: eth_ucy.read_scene_folder(folder) for scene, folder in folders.items()}
    out.mkdir(parents=True, exist_ok=True)
    for (scene, split), target in targets.items():
        dataset = read[scene][split]
        meta = dataset.metadata
        gaps = meta["split_at_gaps"]["tracks"]
        datasets.save(dataset, target)
        click.echo(f"wrote {target}: {len(dataset)} trajectories, {dataset.num_points} points "
                   f"({len(meta['files'])} files, {meta['trajectories_read']} pedestrian "
                   f"tracks, {gaps} split at gaps)")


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


def _horizon(text: str) -> tuple[str, object]:
    """``--horizon 3`` (steps) or ``--horizon 2.5s`` (seconds) as a configuration key."""
    import math

    text = text.strip()
    try:
        if text.endswith("s"):
            seconds = float(text[:-1])
            if not (math.isfinite(seconds) and seconds > 0):
                raise ValueError
            return "task.horizon_seconds", seconds
        steps = int(text)
        if steps < 1:
            raise ValueError
        return "task.horizon", steps
    except ValueError:
        raise FlowbeliefCLIError(f"--horizon takes a positive number of points (e.g. 3) or "
                                 f"of seconds (e.g. 2.5s), got {text!r}") from None


def _list_presets(ctx: click.Context, param: click.Parameter, value: bool) -> None:
    if not value or ctx.resilient_parsing:
        return
    from flowbelief.presets import presets

    for name, entry in presets().items():
        click.echo(f"{name:16s} {entry['description']}")
    ctx.exit()


def _set_threads(ctx: click.Context, param: click.Parameter, value: int | None) -> None:
    if value is not None:
        import torch

        torch.set_num_threads(value)


_threads_option = click.option(
    "--threads", type=click.IntRange(min=1), callback=_set_threads, expose_value=False,
    help="CPU threads for PyTorch [its default: one per core]; give processes that run side "
         "by side (shards) one each, or their threads outnumber the cores and slow them all")


@main.command()
@click.option("--preset", metavar="NAME",
              help="a named recipe (task, model, training); --config, the flags below and "
                   "--set override it (see --list-presets)")
@click.option("--list-presets", is_flag=True, is_eager=True, expose_value=False,
              callback=_list_presets, help="list the presets with one line each and exit")
@click.option("--config", "config_file", type=click.Path(dir_okay=False, path_type=Path),
              help="a TOML run configuration (over --preset); the flags below override it")
@click.option("--data", type=click.Path(dir_okay=False, path_type=Path),
              help="HDF5 trajectories (split by trajectory into train/validation/test)")
@click.option("--task", type=click.Choice(["temporal", "history", "filter", "trajectory"]),
              help="what to predict [default: history]; trajectory: the next --steps points "
                   "jointly")
@click.option("--model", "model_kind",
              type=click.Choice(list(registry.names())),
              help="the estimator [default: flow]; gap-flow (history task, time unknown) "
                   "mixes a known-time flow over the gap law fitted on the data; ukf and pf "
                   "need simulated data (the true model), cv-kalman fits a constant-velocity "
                   "Kalman filter to any data, cv extrapolates the last velocity (with a "
                   "fitted spread)")
@click.option("--conditioner", type=click.Choice(
    ["identity", "mlp", "rnn", "gru", "lstm", "transformer", "transformer-encdec"]),
    help="conditioning network [default: identity for temporal, lstm otherwise]")
@click.option("--family", type=click.Choice(["maf", "nsf", "unaf"]),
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
@click.option("--seed", type=_SEED, help="fixes everything [0]")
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
@_threads_option
@_fail_cleanly
@_locking("out")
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
    from flowbelief.config import RunConfig, merge, read_values
    from flowbelief.data.inputs import InputConfig
    from flowbelief.runs.pipeline import train_run

    if resume and force:
        raise FlowbeliefCLIError("--resume and --force exclude each other")
    values: dict = {}
    if preset is not None:
        from flowbelief.presets import preset as preset_values

        values = preset_values(preset)
    if config_file is not None:
        values = merge(values, read_values(config_file))
    elif resume and preset is None and (out / "config.toml").exists():
        values = read_values(out / "config.toml")
    flags: dict = {}
    pairs = {"data.path": str(data) if data else None, "task.kind": task,
             "model.kind": model_kind, "model.conditioner.kind": conditioner,
             "model.flow.family": family, "task.window": window,
             "task.known_time": known_time, "task.steps": steps,
             "task.step_seconds": step_seconds,
             "task.target": list(_names(target, "--target")) if target else None,
             "model.inputs": None if inputs is None else (
                 InputConfig() if inputs == "derived" else InputConfig.published()).to_dict(),
             "train.iterations": iterations,
             "train.batch_size": batch_size, "train.lr": lr, "train.seed": seed,
             "train.schedule": schedule, "train.device": device,
             "data.streaming": streaming, "train.tensorboard": tensorboard}
    for key, value in pairs.items():
        if value is not None:
            _set_path(flags, key, value)
    for item in settings:
        key, sep, text = item.partition("=")
        if not sep or not key:
            raise FlowbeliefCLIError(f"--set takes KEY=VALUE, got {item!r}")
        _set_path(flags, key.strip(), _parse_value(text.strip()))
    if horizon is not None:
        _set_path(flags, *_horizon(horizon))
    values = merge(values, flags)
    kind = values.get("task", {}).get("kind", "history")
    conditioner_table = values.setdefault("model", {}).setdefault("conditioner", {})
    conditioner_table.setdefault("kind", "identity" if kind == "temporal" else "lstm")
    config = RunConfig.from_dict(values)
    from flowbelief.runs import distributed

    finished = resume and (out / "metrics.json").exists()  # checked, then left as it is
    try:
        try:
            summary = dict(train_run(config, out, resume=resume, force=force,
                                     progress=not quiet,
                                     accept_data_change=accept_data_change))
        except KeyboardInterrupt:
            if not distributed.context(config.train.device).main:
                raise
            if force:
                note = (f"interrupted: {out} is as it was (the new run was trained beside "
                        "it); run the same command again to redo it")
            elif (out / "config.toml").exists():
                note = (f"interrupted: {out} holds the unfinished run (its last checkpoint); "
                        f"continue it with: flowbelief train --resume --out {out}")
            else:
                note = "interrupted before the run started; nothing was written"
            click.echo(f"\n{note}", err=True)
            sys.exit(130)
        if distributed.context(config.train.device).main:  # rank 0 alone reports
            short = summary.pop("short_trajectories", {}) or {}
            for part, count in short.items():
                if count:
                    click.echo(f"warning: {count} {part} trajectories are too short for the "
                               f"{config.task.kind} task (fewer than {config.task.min_points} "
                               "points" + (", or no point at the horizon"
                                           if config.task.horizon_seconds else "")
                               + ") and give no pairs", err=True)
            if finished:
                click.echo(f"{out}: already finished, with these settings on this data "
                           "(nothing to resume; --force retrains it)")
            else:
                click.echo(f"wrote {out}: " + ", ".join(f"{k} {v}"
                                                        for k, v in summary.items()))
    finally:
        distributed.shutdown()


_device_option = click.option(
    "--device", default=None, metavar="DEVICE",
    help="where the model computes: cpu, cuda, cuda:N or mps [default: cpu]")


# --- evaluate --------------------------------------------------------------------------------
@main.command()
@click.argument("run_dir", type=click.Path(file_okay=False, path_type=Path))
@click.option("--data", type=click.Path(dir_okay=False, path_type=Path),
              help="trajectories to score on [default: the run's own file, test split]")
@click.option("--split", type=click.Choice(["test", "val", "train", "all"]), default="test",
              show_default=True, help="with the run's own data file: which part to score")
@click.option("--seed", type=_SEED, default=0, show_default=True,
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
@_device_option
@_threads_option
@_fail_cleanly
@_locking("run_dir")
def evaluate(run_dir: Path, data: Path | None, split: str, seed: int, kl_draws: int,
             coverage_contexts: int, against: Path | None, as_json: bool,
             accept_data_change: bool, device: str | None) -> None:
    """Score RUN_DIR on held-out data (also written to RUN_DIR: evaluation.json for its own
    test split, evaluation-SPLIT.json for another split, evaluation-FILE-HASH.json for
    another data file)."""
    import json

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
    bound = " (a lower bound)" if result["log_likelihood_is_bound"] else ""
    rows = [
        ("data", result["data"]),
        ("model", f"{result['model']}" + ("" if not registry.kind(result["model"]).learned else
                                           f" / {result['conditioner']}")
         + f" on the {result['task']} task"),
        ("targets scored", f"{result['n']}"),
        (f"log-likelihood, standardized{bound}",
         f"{result['log_likelihood_std']:.4f} +- {result['log_likelihood_std_se']:.4f}"),
        (f"log-likelihood, physical (nats){bound}",
         f"{result['log_likelihood']:.4f} +- {result['log_likelihood_se']:.4f}"),
    ]
    if result.get("short_trajectories"):
        rows.append(("trajectories too short for the task (skipped)",
                     f"{result['short_trajectories']} of {result['trajectories']}"))
    rows += [(f"HPD coverage at {k} (nominal)", f"{v:.3f}")
             for k, v in result["coverage"].items()]
    if "energy_score" in result:
        rows += [("energy score (lower is better)",
                  f"{result['energy_score']:.4f} +- {result['energy_score_se']:.4f}"),
                 ("RMSE of the mean / of the most likely sample",
                  f"{result['rmse_mean']:.4f} / {result['rmse_mode']:.4f}"),
                 ("minADE / minFDE, best of 20",
                  f"{result['min_ade_20']:.4f} / {result['min_fde_20']:.4f}"),
                 (f"sharpness: mean 0.95 HPD volume ({result['sharpness_units']})",
                  f"{result['sharpness_hpd95']:.4g} +- {result['sharpness_hpd95_se']:.2g}")]
        if result.get("nonfinite_samples"):
            rows.append(("non-finite samples (replaced by finite draws of their belief)",
                         f"{result['nonfinite_samples']:.2%}"))
    if "ade_1" in result:
        rows += [(f"log-likelihood per step ({result['steps']} steps, nats)",
                  f"{result['log_likelihood_per_step']:.4f}"),
                 ("ADE / FDE of the mean path (K = 1)",
                  f"{result['ade_1']:.4f} / {result['fde_1']:.4f}"),
                 ("ADE / FDE of the most likely sampled path",
                  f"{result['ade_1_mode']:.4f} / {result['fde_1_mode']:.4f}"),
                 ("KDE NLL from samples (nats per step)",
                  f"{result['kde_nll']:.4f} +- {result['kde_nll_se']:.4f}")]
        rows += [(f"final position's HPD coverage at {k} (KDE)", f"{v:.3f}")
                 for k, v in result["final_coverage"].items()]
    if "kl_t13_mean" in result:
        rows += [("KL at t = 13 s (mean +- std over draws)",
                  f"{result['kl_t13_mean']:.4f} +- {result['kl_t13_std']:.4f}"),
                 ("KL noise floor (data vs data)",
                  f"{result['kl_noise_floor_mean']:.4f} +- {result['kl_noise_floor_std']:.4f}"),
                 ("log-likelihood at t = 13 s, physical",
                  f"{result['log_likelihood_t13']:.4f} +- {result['log_likelihood_t13_se']:.4f}")]
    if "against" in result:
        other = result["against"]
        rows += [(f"against {other['run']} ({other['model']}), its log-likelihood (nats)",
                  f"{other['log_likelihood']:.4f}"),
                 ("paired difference, this minus that (nats)",
                  f"{other['difference']:+.4f} +- {other['difference_se']:.4f} (SE clustered "
                  f"by trajectory, {other['n']} pairs)")]
    width = max(len(k) for k, _ in rows)
    for key, value in rows:
        click.echo(f"{key:<{width}}  {value}")
    if result.get("by_step"):
        click.echo("\nby step ahead:")
        click.echo(f"{'step':>5} {'mean path error':>16} {'best of 20':>11} {'KDE NLL':>8}")
        for row in result["by_step"]:
            click.echo(f"{row['step']:>5} {row['displacement_mean']:>16.3f} "
                       f"{row['min_displacement_20']:>11.3f} {row['kde_nll']:>8.3f}")
    if result.get("by_horizon"):
        click.echo("\nby time ahead of the last observation (s):")
        click.echo(f"{'ahead':>10} {'pairs':>7} {'log-lik. (nats)':>20} {'cov. 0.95':>9} "
                   f"{'energy':>8} {'RMSE':>8} {'minFDE20':>8}")
        for row in result["by_horizon"]:
            sampled = (f"{row['coverage_0.95']:>9.3f} {row['energy_score']:>8.3f} "
                       f"{row['rmse_mean']:>8.3f} {row['min_fde_20']:>8.3f}"
                       if row["n_sampled"] else f"{'(none sampled)':>35}")
            click.echo(f"{row['ahead_s']:>10} {row['n']:>7} "
                       f"{row['log_likelihood']:>10.3f} +- {row['log_likelihood_se']:<6.3f} "
                       f"{sampled}")
    write_json(result, target)


# --- benchmark -------------------------------------------------------------------------------
@main.group()
def benchmark() -> None:
    """Standard benchmarks of the field, with their own data and protocol."""


@benchmark.command(name="eth-ucy")
@click.argument("root", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--out", "-o", type=click.Path(file_okay=False, path_type=Path), required=True,
              help="where the data, runs, metrics.json and report.md go (rerun to resume)")
@click.option("--scenes", metavar="A,B,...",
              help="the scenes to run [every one ROOT has: eth, hotel, univ, zara1, zara2]")
@click.option("--iterations", type=click.IntRange(min=1),
              help="the flow's training steps [the trajectory-best preset's: 4000]")
@click.option("--seed", type=_SEED, default=0, show_default=True)
@click.option("--samples", type=_Integer(20, MAX_DRAWS), default=100, show_default=True,
              help="samples per case for the sampled metrics (a flow samples its 24 "
                   "dimensions one at a time: cost grows with this)")
@click.option("--quiet", "-q", is_flag=True, help="no progress bar")
@_fail_cleanly
@_hdf5_writer
@_locking("out")
def benchmark_eth_ucy(root: Path, out: Path, scenes: str | None, iterations: int | None,
                      seed: int, samples: int, quiet: bool) -> None:
    """The ETH/UCY pedestrian protocol on the release in ROOT (ROOT/SCENE/{train,val,test}/
    *.txt): 8 observed steps, 12 predicted, leave one scene out; trains the flow, cv and
    cv-kalman per scene and writes OUT/report.md and OUT/metrics.json."""
    from flowbelief.experiments.eth_ucy import run_benchmark

    run_benchmark(root, out, scenes=_names(scenes, "--scenes") if scenes else None,
                  iterations=iterations, seed=seed, samples=samples, echo=click.echo,
                  progress=not quiet)


# --- reproduce -------------------------------------------------------------------------------
def _echo_status(profile: str, out: Path) -> None:
    """Print ``reproduce --status``: one line per (run, seed) item, then a summary naming
    the shards (of one item each) still to run."""
    from flowbelief.experiments import shard_status
    from flowbelief.experiments.report import format_duration

    rows = shard_status(profile, out)
    width = max(len(r["run"]) for r in rows)
    for r in rows:
        state = r["state"]
        if state == "training":
            state += f" (iteration {r['iteration']:,} of {r['iterations']:,}"
            if "it_per_s" in r:
                state += f", {r['it_per_s']:.2f} it/s"
            if "training_left_s" in r:
                state += f", about {format_duration(r['training_left_s'])} left"
            state += ")"
        elif state == "not started" and "training_left_s" in r:
            state += (f" (about {format_duration(r['training_left_s'])} of training, as "
                      "its trained seeds took)")
        if "log_likelihood_std" in r:
            state += f" {r['log_likelihood_std']:.3f}"
            if "log_likelihood_std_se" in r:
                state += f" ± {r['log_likelihood_std_se']:.3f}"
        if "kl_t13_mean" in r:
            state += f", KL at 13 s {r['kl_t13_mean']:.3f}"
        if "gap" in r:
            gap = r["gap"]
            side = "below" if gap["nats"] >= 0 else "above"
            state += (f", {abs(gap['nats']):.3f} ± {gap['se']:.3f} nats {side} "
                      f"{gap['against']} (paired)")
        if r.get("train_time_s") is not None:
            took = f"{r['train_time_s'] / 60:.1f} min"
            state = (f"trained in {took}, not scored yet" if state == "trained" else
                     f"{state}, trained in {took}")
        if r.get("other_settings"):
            state += ("; scored with evaluation settings other than the profile's: its "
                      "shard (or collecting) scores it again")
        if "process" in r:
            state += f", being written by process {r['process']}"
        click.echo(f"{r['item']:>3}  {r['run']:<{width}}  seed {r['seed']}  {state}")
    to_train = [r for r in rows if r["state"] in ("training", "not started")]
    if to_train:
        known = [r["training_left_s"] for r in to_train if "training_left_s" in r]
        unknown = len(to_train) - len(known)
        click.echo(f"training left: about {format_duration(sum(known))} of one process at "
                   f"the speeds measured so far, over {len(known)} items" +
                   (f"; {unknown} more not estimated (no seed of their run has trained yet)"
                    if unknown else "") + "; scoring not included")
    left = [r["item"] for r in rows if r["state"] != "scored" or r.get("other_settings")]
    counts = {s: sum(r["state"] == s for r in rows)
              for s in ("scored", "trained", "training", "not started")}
    rescore = sum(bool(r.get("other_settings")) for r in rows)
    done = [f"{n} {s}" for s, n in counts.items()]
    if rescore:
        done[0] += f" ({rescore} with other evaluation settings)"
    click.echo(f"{out}: " + ", ".join(done) + f" of {len(rows)}" +
               (f"; to run: --shard I/{len(rows)} for I in {_ranges(left)}" if left else
                "; every run is done: run reproduce without --shard to collect them"))
    if (out / "metrics.json").exists():
        from flowbelief.experiments import read_results

        files = read_results(out)["manifest"]  # refuses a report or figure not as listed
        click.echo(f"collected: {out / 'report.md'} and {len(files) - 1} figures match "
                   "the manifest in metrics.json")


def _ranges(numbers: list[int]) -> str:
    """Sorted ``[1, 2, 3, 7, 9, 10]`` as ``1-3, 7, 9-10``."""
    runs: list[list[int]] = []
    for n in numbers:
        if runs and runs[-1][1] == n - 1:
            runs[-1][1] = n
        else:
            runs.append([n, n])
    return ", ".join(str(a) if a == b else f"{a}-{b}" for a, b in runs)


@main.command()
@click.option("--quick", "profile", flag_value="quick", default=True,
              help="reduced settings, about 6 minutes on 2 CPU cores (default)")
@click.option("--full", "profile", flag_value="full",
              help="the paper's settings (100,000 trajectories, 3,000 / 10,000 iterations, "
                   "batch 2,048, 3 seeds; the presets at 40,000): about 22 hours of one CPU "
                   "core; see --jobs and --shard")
@click.option("--profile", "profile", help="another profile: 'tiny' (seconds, for tests) or a "
              "TOML file")
@click.option("--out", "-o", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="output directory [default: results/PROFILE]")
@click.option("--force", is_flag=True, help="redo everything instead of reusing finished runs")
@click.option("--shard", metavar="I/N",
              help="train and score only every N-th run (one run per seed), from the I-th, "
                   "into --out, without figures or report; after all N shards, the same "
                   "command without --shard collects them (reusing every finished run)")
@click.option("--status", is_flag=True,
              help="only show where each run (one per seed, numbered as --shard counts them) "
                   "stands in --out: scored (its score and paired gap), trained, training "
                   "(iteration, speed, time left) or not started; changes nothing")
@click.option("--jobs", "-j", type=click.IntRange(min=1), default=1, show_default=True,
              help="train and score this many runs at once, each in its own process (a "
                   "--shard of one run; logs in --out/logs), then collect them; each gets "
                   "--threads threads [default: the cores divided among the jobs]")
@click.option("--quiet", "-q", is_flag=True, help="no progress bars")
@_threads_option
@_fail_cleanly
@_hdf5_writer
def reproduce(profile: str, out: Path | None, force: bool, shard: str | None, status: bool,
              jobs: int, quiet: bool) -> None:
    """Reproduce the paper's tables and figures from nothing: simulate, train every model,
    score all on held-out data, draw the figures, write DIR/report.md and DIR/metrics.json.

    Re-running skips finished steps; an interrupted run continues where it stopped."""
    from flowbelief.experiments import reproduce as run_reproduce

    out = out or Path("results") / Path(profile).stem
    if status:
        if force or shard is not None or jobs > 1:
            raise FlowbeliefCLIError("--status only reads: it takes no --force, --shard or "
                                     "--jobs")
        _echo_status(profile, out)
        return
    if shard is not None and jobs > 1:
        raise FlowbeliefCLIError("--shard and --jobs exclude each other (--jobs runs the "
                                 "shards itself, one run each)")
    if shard is not None:
        if force:
            raise FlowbeliefCLIError("--shard and --force exclude each other (a shard never "
                                     "deletes the runs of the others)")
        from flowbelief.experiments import reproduce_shard

        done = reproduce_shard(profile, out, shard, progress=not quiet)
        click.echo(f"shard {done['shard']}: {len(done['runs'])} runs in {out / 'runs'} "
                   f"({done['elapsed_s']:.0f} s); when every shard is done, run the same "
                   "command without --shard to collect them")
        if done["busy"]:
            click.echo(f"skipped {len(done['busy'])} runs that another process is writing "
                       f"(a shard started twice?): {', '.join(done['busy'])}; this shard is "
                       "complete only when that process has finished them")
        return
    from flowbelief.locks import exclusive

    ran = None  # with --jobs: how its shard processes ran, for the report
    with exclusive(out):  # shards share --out by design; a whole reproduce does not
        if jobs > 1:
            import time

            import torch
            from click.core import ParameterSource

            from flowbelief.experiments.jobs import run_jobs, threads_per_job
            from flowbelief.experiments.reproduce import clear_outputs

            if force:
                clear_outputs(out)
            given = click.get_current_context().get_parameter_source("threads")
            threads = torch.get_num_threads() if given == ParameterSource.COMMANDLINE \
                else threads_per_job(jobs)
            start = time.perf_counter()
            shards = run_jobs(profile, out, jobs, threads=threads)
            ran = {"jobs": jobs, "threads": threads, "shards": shards,
                   "elapsed_s": round(time.perf_counter() - start, 1)}
            force = False  # cleared above; the collect reuses what the jobs made
        metrics = run_reproduce(profile, out, force=force, progress=not quiet, jobs=ran)
    click.echo(f"wrote {out / 'report.md'} and {out / 'metrics.json'} "
               f"({metrics['elapsed_s']:.0f} s)")


# --- predict ---------------------------------------------------------------------------------
@main.command()
@click.argument("run_dir", type=click.Path(file_okay=False, path_type=Path))
@click.option("--history", type=click.Path(dir_okay=False, path_type=Path),
              help="CSV (or Parquet) with a time column and the model's observation columns "
                   "(time,obs_x,obs_y for simulated data; imported data: its own names); "
                   "other columns are ignored")
@click.option("--at", type=float, default=None,
              help="the target time (models trained with --known-time; the temporal task's t)")
@click.option("--plot", type=click.Path(dir_okay=False, path_type=Path),
              help="draw the HPD regions over the observations to this PNG")
@click.option("--samples", type=_Integer(1, MAX_DRAWS), default=None,
              help="also draw N samples from the belief (with --out)")
@click.option("--out", "-o", type=click.Path(dir_okay=False, path_type=Path),
              help="CSV file for the samples")
@click.option("--seed", type=_SEED, default=0, show_default=True)
@click.option("--force", is_flag=True, help="overwrite existing --out and --plot files (never "
                                            "an input)")
@_device_option
@_fail_cleanly
@_locking("out", "plot")
def predict(run_dir: Path, history: Path | None, at: float | None, plot: Path | None,
            samples: int | None, out: Path | None, seed: int, force: bool,
            device: str | None) -> None:
    """Print the belief of RUN_DIR's model for one history: mean, covariance, modes and the
    areas of its highest-density regions."""
    from flowbelief.runs.estimator import load

    if (samples is None) != (out is None):
        raise FlowbeliefCLIError("--samples and --out go together")
    if out is not None and plot is not None and out.resolve() == plot.resolve():
        raise FlowbeliefCLIError(f"--out and --plot name the same file ({out})")
    _check_outputs([out, plot], force, [("--history", history), *_run_files(run_dir)])
    estimator = load(run_dir, device=device)
    if estimator.task.kind == "temporal":
        if at is None:
            raise FlowbeliefCLIError("a temporal model needs --at T (the time to predict)")
        belief = estimator.belief(at, seed=seed)
        times = observations = None
    else:
        if history is None:
            raise FlowbeliefCLIError("this model needs --history FILE.csv")
        from flowbelief.data.importers import read_history

        names = dict.fromkeys(["time", estimator.time_name, "t"])
        times, observations = read_history(history, estimator.observation_names, list(names))
        belief = estimator.belief(times, observations, at=at, seed=seed)
    if estimator.task.kind == "trajectory":
        _predict_paths(estimator, belief, observations, plot, samples, out, seed)
        return
    names = _target_names(estimator, belief.dim)
    units = _units(estimator, names)
    click.echo(f"belief over {', '.join(names)}: {_what_is_predicted(estimator.task, at)}")
    mean, cov = belief.mean.cpu().numpy(), belief.covariance_matrix.cpu().numpy()
    width = max(len(n) for n in names)
    click.echo("mean:")
    for name, value, unit in zip(names, mean, units, strict=True):
        click.echo(f"  {name:<{width}}  {value:.4g}{f' {unit}' if unit else ''}")
    click.echo("covariance:" + ("" if not any(units) else
                                f" (units: products of {', '.join(u or '1' for u in units)})")
               + "  [mean and covariance: Monte-Carlo estimates]")
    click.echo("  " + " " * width + "".join(f"  {n:>11}" for n in names))
    for name, row in zip(names, cov, strict=True):
        click.echo(f"  {name:<{width}}" + "".join(f"  {v:>11.4g}" for v in row))
    if belief.dim == 2:
        xlim, ylim = belief.bounds()
        area = "*".join(u for u in units if u) if all(units) else ""
        area = {"m*m": "m^2"}.get(area, area)
        for rank, (x, y, logp) in enumerate(belief.modes(xlim, ylim), 1):
            click.echo(f"mode {rank}: {names[0]} = {x:.4g}, {names[1]} = {y:.4g} "
                       f"(log-density {logp:.3f})")
        for p in (0.68, 0.95, 0.997):
            click.echo(f"HPD region {p}: area {belief.hpd_area(p, xlim, ylim):.4g}"
                       + (f" {area}" if area else ""))
    if plot is not None:
        if belief.dim != 2:
            raise FlowbeliefCLIError(f"--plot draws 2-D beliefs; this model's target has "
                                     f"{belief.dim} dimensions")
        _plot_belief(belief, observations, estimator, names, units, at, plot)
        click.echo(f"wrote {plot}")
    if samples is not None:
        _write_samples(belief, samples, seed, names, out)
        click.echo(f"wrote {samples} samples to {out}")


def _run_files(run_dir: Path) -> list[tuple[str, Path]]:
    """The files of ``run_dir`` as ``(what, path)`` inputs for ``files.check_output``."""
    if not run_dir.is_dir():
        return []
    return [(f"a file of the run {run_dir}", path) for path in sorted(run_dir.rglob("*"))
            if path.is_file()]


def _check_outputs(paths: list[Path | None], force: bool,
                   inputs: list[tuple[str, Path | None]]) -> None:
    """Refuse, before anything is computed, outputs that are inputs, that are not regular
    files, or that exist without ``--force`` (``files.check_output``)."""
    from flowbelief.files import check_output

    for path in paths:
        if path is not None:
            check_output(path, force=force, inputs=inputs)


def _predict_paths(estimator, belief, observations, plot: Path | None,  # noqa: ANN001
                   samples: int | None, out: Path | None, seed: int) -> None:
    """``predict`` for a trajectory model: the mean path with its spread per step, a figure
    of sampled paths coloured by their joint log-density, samples as rows of paths."""
    import numpy as np

    steps, d = estimator.task.event_shape
    columns = list(estimator.task.target)
    units = _units(estimator, columns)
    click.echo(f"joint belief over the next {steps} points ({', '.join(columns)} at each)")
    mean = belief.mean.cpu().numpy().reshape(steps, d)
    std = np.sqrt(np.diag(belief.covariance_matrix.cpu().numpy())).reshape(steps, d)
    click.echo("mean path +- std per step [Monte-Carlo estimates]:")
    click.echo(f"{'step':>6}" + "".join(f"  {c + (f' ({u})' if u else ''):>20}"
                                        for c, u in zip(columns, units, strict=True)))
    for k in range(steps):
        click.echo(f"{k + 1:>6}" + "".join(f"  {mean[k, j]:>10.4g} +- {std[k, j]:<7.3g}"
                                           for j in range(d)))
    if plot is not None:
        if d != 2:
            raise FlowbeliefCLIError(f"--plot draws 2-D paths; this model's steps have {d} "
                                     "values")
        _plot_paths(belief, observations, estimator, columns, units, plot, seed)
        click.echo(f"wrote {plot}")
    if samples is not None:
        _write_samples(belief, samples, seed,
                       [f"{c}@{k + 1}" for k in range(steps) for c in columns], out)
        click.echo(f"wrote {samples} sampled paths to {out} (a row per path)")


def _write_samples(belief, samples: int, seed: int, columns: list[str], out: Path  # noqa: ANN001
                   ) -> None:
    """``samples`` draws of ``belief`` as a CSV with a header, atomically."""
    import numpy as np

    from flowbelief.files import atomic_path

    draws = belief.sample(samples, seed=seed).detach().cpu().numpy()
    with atomic_path(out) as tmp:
        np.savetxt(tmp, draws, delimiter=",", header=",".join(columns), comments="",
                   fmt="%.9g")  # float32 round-trips in 9 digits


def _plot_paths(belief, observations, estimator, columns, units, path: Path,  # noqa: ANN001
                seed: int, count: int = 50) -> None:
    import matplotlib.pyplot as plt
    import numpy as np
    import torch

    from flowbelief.evaluation.plots import plot_paths, save_figure

    steps, d = estimator.task.event_shape
    with torch.inference_mode():
        draws = belief.sample(count, seed=seed)
        logp = belief.log_prob(draws).cpu().numpy()
    paths = draws.cpu().numpy().reshape(count, steps, d)
    last = observations[-1, :2] if observations is not None else paths[0, 0]
    # every path starts at the last observation
    starts = np.broadcast_to(last, (count, 1, d))
    fig, ax = plt.subplots(figsize=(6.5, 5), layout="constrained")
    lines, left_out = plot_paths(ax, np.concatenate([starts, paths], axis=1), logp)
    if lines is not None:
        fig.colorbar(lines, ax=ax, label="joint log-density of the sampled path (nats)")
    finite = np.isfinite(paths).all(axis=(1, 2))
    mean = paths[finite].mean(axis=0)
    ax.plot([last[0], *mean[:, 0]], [last[1], *mean[:, 1]], "r--", lw=1.5, label="mean path")
    if observations is not None and observations.shape[1] >= 2:
        ax.plot(observations[:, 0], observations[:, 1], "k.-", lw=0.8, label="observations")
    ax.autoscale_view()
    ax.set_xlabel(columns[0] + (f" ({units[0]})" if units[0] else ""))
    ax.set_ylabel(columns[1] + (f" ({units[1]})" if units[1] else ""))
    ax.set_title(f"{count} sampled paths of the next {steps} points"
                 + (f" ({left_out} not finite, not drawn)" if left_out else ""), fontsize=9)
    ax.legend(fontsize=8, loc="best", framealpha=0.85)
    save_figure(fig, path)


def _target_names(estimator, dim: int) -> list[str]:  # noqa: ANN001
    target = list(estimator.data.get("target") or estimator.task.target)
    return target if len(target) == dim else [f"x{i}" for i in range(dim)]


def _units(estimator, names: list[str]) -> list[str]:  # noqa: ANN001
    """Units of the simulator's columns; imported data's are the user's (unknown here)."""
    if estimator.data.get("layout") == "imported":
        return ["" for _ in names]
    known = {"x": "m", "y": "m", "theta": "rad", "v": "m/s", "phi": "rad", "psi": "",
             "obs_x": "m", "obs_y": "m"}
    return [known.get(n, "") for n in names]


def _what_is_predicted(task, at: float | None) -> str:  # noqa: ANN001
    if task.kind == "temporal":
        return f"the position at t = {at:g} s"
    if task.kind == "filter":
        return "the state at the last observation"
    if task.known_time:
        return f"at t = {at:g} s (given with --at)"
    if task.horizon_seconds is not None:
        return f"{task.horizon_seconds:g} s after the last observation"
    if task.horizon == 1:
        return "the next kept point after the last observation (its time unknown)"
    return f"{task.horizon} kept points after the last observation (its time unknown)"


def _plot_belief(belief, observations, estimator, names, units, at, path: Path  # noqa: ANN001
                 ) -> None:
    """The belief's HPD regions and density over the observations, with a legend."""
    import matplotlib.pyplot as plt

    from flowbelief.evaluation.plots import LEVEL_STYLES, plot_hpd, save_figure

    (x0, x1), (y0, y1) = belief.bounds(margin=0.5)
    if observations is not None and observations.shape[1] >= 2:  # the whole picture shaded
        x0, x1 = min(x0, observations[:, 0].min()), max(x1, observations[:, 0].max())
        y0, y1 = min(y0, observations[:, 1].min()), max(y1, observations[:, 1].max())
        pad_x, pad_y = 0.05 * (x1 - x0), 0.05 * (y1 - y0)
        x0, x1, y0, y1 = x0 - pad_x, x1 + pad_x, y0 - pad_y, y1 + pad_y
    fig, ax = plt.subplots(figsize=(6.5, 5), layout="constrained")
    plot_hpd(ax, belief, xlim=(x0, x1), ylim=(y0, y1), n=300, color="C3")
    for level, style in LEVEL_STYLES.items():
        ax.plot([], [], color="C3", linestyle=style, label=f"{level:g} HPD region")
    if observations is not None and observations.shape[1] >= 2:
        obs_names = estimator.observation_names
        ax.plot(observations[:, 0], observations[:, 1], "k.-", lw=0.6,
                label=f"observations ({obs_names[0]}, {obs_names[1]})")
        ax.plot(*observations[-1, :2], "ko", mfc="none", ms=9, label="last observation")
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_xlabel(names[0] + (f" ({units[0]})" if units[0] else ""))
    ax.set_ylabel(names[1] + (f" ({units[1]})" if units[1] else ""))
    ax.set_title(f"belief over ({names[0]}, {names[1]}): "
                 f"{_what_is_predicted(estimator.task, at)}", fontsize=9)
    ax.legend(fontsize=8, loc="best", framealpha=0.85)
    save_figure(fig, path)


# --- plot-loss -------------------------------------------------------------------------------
@main.command(name="plot-loss")
@click.argument("run_dir", type=click.Path(file_okay=False, path_type=Path))
@click.option("--out", "-o", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="the PNG to write [default: RUN_DIR/loss.png, redrawn each time]")
@click.option("--force", is_flag=True, help="replace an existing --out file")
@_fail_cleanly
@_locking("out")
def plot_loss(run_dir: Path, out: Path | None, force: bool) -> None:
    """Draw RUN_DIR's training loss and validation log-likelihood (from its loss.csv; also
    of an unfinished run, up to its last checkpoint)."""
    from flowbelief.evaluation.plots import loss_log_figure, save_figure

    default = out is None
    out = out or run_dir / "loss.png"
    _check_outputs([out], force or default, [("the run's loss.csv", run_dir / "loss.csv")])
    save_figure(loss_log_figure(run_dir / "loss.csv", title=str(run_dir)), out)
    click.echo(f"wrote {out}")


# --- export ----------------------------------------------------------------------------------
@main.command(name="export")
@click.argument("run_dir", type=click.Path(file_okay=False, path_type=Path))
@click.option("--out", "-o", type=click.Path(dir_okay=False, path_type=Path), required=True,
              help="output prefix: writes OUT.log_prob.pt2, OUT.sample.pt2 and OUT.json (what "
                   "the programs take and give)")
@click.option("--max-steps", type=click.IntRange(min=1), default=64, show_default=True,
              help="recurrent models: the fixed (padded) history width of the programs")
@click.option("--force", is_flag=True, help="replace an existing export at --out (never a "
                                            "file of RUN_DIR)")
@_fail_cleanly
@_locking("out")
def export_command(run_dir: Path, out: Path, max_steps: int, force: bool) -> None:
    """Export RUN_DIR's flow (log_prob and sample) as torch.export programs for use outside
    flowbelief; OUT.json, written last, holds each program's SHA-256."""
    from flowbelief.export import export_estimator, output_paths
    from flowbelief.runs.estimator import load

    _check_outputs(list(output_paths(out).values()), force, _run_files(run_dir))
    estimator = load(run_dir)
    click.echo(f"exporting {run_dir} (recurrent models take up to a minute)")
    paths = export_estimator(estimator, out, max_steps=max_steps,
                             progress=lambda line: click.echo(f"  {line}"))
    for name, path in paths.items():
        click.echo(f"wrote {path} ({name})")


if __name__ == "__main__":
    main()

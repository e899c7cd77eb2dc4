"""The data commands: ``simulate``, ``merge`` and ``import``."""

from __future__ import annotations

__all__ = ["import_command", "merge", "simulate"]

import sys
import warnings
from collections.abc import Callable
from pathlib import Path

import click
from click.core import ParameterSource

from flowbelief.cli.common import (
    SEED,
    FlowbeliefCLIError,
    check_outputs,
    fail_cleanly,
    hdf5_writer,
    locking,
    parameter,
)
from flowbelief.data import eth_ucy, tables
from flowbelief.vehicle.model import VehicleConfig

Command = Callable[..., object]


def _vehicle_options(func: Command) -> Command:
    """One option per vehicle parameter (``--dt``, ``--wheel-base``, ...), each defaulting
    to the scenario's value."""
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


@click.command()
@click.argument("scenario", type=click.Choice(["unimodal", "bimodal", "localization"]),
                required=False)
@click.option("--map", "map_source", default=None, metavar="NAME|FILE.yaml|FILE.npy",
              help="with localization: the map (built-in corridor or hall, a ROS map_server "
                   "YAML, or a .npy grid with --set system.map_resolution=R); default "
                   "corridor")
@click.option("--system", default=None, metavar="NAME|FILE.py:CLASS",
              help="simulate this system instead of the vehicle: a shipped one (pendulum, "
                   "bearing-only, linear-gaussian, linear-controlled), an installed plugin, "
                   "or a class in a "
                   "Python file (see docs/systems.md)")
@click.option("--set", "settings", multiple=True, metavar="system.KEY=VALUE",
              help="with --system: one of its parameters (repeatable)")
@click.option("--every", type=click.IntRange(min=1), default=None,
              help="with --system: observe every K-th step (a regular sensor) instead of "
                   "dropping steps at random (--keep-prob)")
@click.option("--trajectories", "-n", type=click.IntRange(min=1), default=100_000,
              show_default=True, help="number of trajectories")
@click.option("--seed", type=SEED, default=0, show_default=True,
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
@fail_cleanly
@hdf5_writer
@locking("out", "plot")
def simulate(scenario: str | None, map_source: str | None, system: str | None,
             settings: tuple[str, ...],
             every: int | None, trajectories: int, seed: int, out: Path, keep_prob: float,
             no_noise: bool, variant: str, layout: str, published_positions: str,
             part: str | None, workers: int, plot: Path | None, force: bool,
             **vehicle: float | None) -> None:
    """Simulate SCENARIO (unimodal or bimodal) vehicle trajectories, or any --system, and
    write them to HDF5. SCENARIO localization is the system of that name (a robot with
    odometry and a laser in the --map), observed every step.

    The flowbelief layout is written block by block (10,000 trajectories in memory at a
    time), so any number of trajectories fits; the bits do not depend on --part or
    --workers. A system's file holds its full true states beside the observations, and
    records the system and its parameters, which the pf, ukf and ekf filters read.
    """
    if map_source is not None and scenario != "localization":
        raise FlowbeliefCLIError("--map is for SCENARIO localization")
    if scenario == "localization":
        if system is not None:
            raise FlowbeliefCLIError("SCENARIO localization is a system: leave out --system")
        system, scenario, every = "localization", None, every or 1
        if map_source is not None:
            settings = (*settings, f"system.map={map_source}")
    if system is not None:
        _simulate_system(system, scenario, settings, every, trajectories, seed, out,
                         keep_prob, workers, force, vehicle)
        return
    if scenario is None:
        raise FlowbeliefCLIError("name a SCENARIO (unimodal or bimodal) or a --system")
    if settings or every is not None:
        raise FlowbeliefCLIError("--set and --every are for --system")
    # here, not at the top: hdf5 and the simulator's writers import torch; --help must not
    from tqdm import tqdm

    from flowbelief.data import hdf5 as datasets
    from flowbelief.data.published import save_published
    from flowbelief.vehicle.simulator import block_size, part_blocks, simulate_file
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
        from flowbelief.evaluation.plots import dataset_figure, save_figure  # matplotlib

        save_figure(dataset_figure(dataset, title=f"{scenario} dataset"), plot)
        click.echo(f"wrote {plot}")


def _simulate_system(source: str, scenario: str | None, settings: tuple[str, ...],
                     every: int | None, trajectories: int, seed: int, out: Path,
                     keep_prob: float, workers: int, force: bool,
                     vehicle: dict[str, float | None]) -> None:
    """``simulate --system``: the system's trajectories straight to ``out``."""
    # here, not at the top: the systems and hdf5 import torch; --help must not
    from tqdm import tqdm

    from flowbelief.data import hdf5 as datasets
    from flowbelief.runs.settings import parse_setting
    from flowbelief.systems import make_system, record
    from flowbelief.systems.simulate import Schedule, block_size, simulate_file

    ctx = click.get_current_context()
    refused = [parameter(ctx, n).opts[-1] for n in _VEHICLE_ONLY
               if ctx.get_parameter_source(n) not in (None, ParameterSource.DEFAULT)]
    refused += [f"--{n.replace('_', '-')}" for n, v in vehicle.items()
                if v is not None and n not in ("dt", "horizon")]
    if scenario is not None:
        refused.insert(0, f"SCENARIO {scenario}")
    if refused:
        raise FlowbeliefCLIError(f"{', '.join(refused)}: for the vehicle, not with --system")
    check_outputs([out], force, [])
    parameters = {}
    for item in settings:
        key, value = parse_setting(item)
        if not key.startswith("system."):
            raise FlowbeliefCLIError(f"--set {item}: simulate sets system.KEY=VALUE only")
        parameters[key.removeprefix("system.")] = value
    made = make_system(source, parameters)
    times = {k: v for k, v in vehicle.items() if k in ("dt", "horizon") and v is not None}
    schedule = Schedule(keep_prob=keep_prob, every=every or 0, **times)
    with tqdm(total=trajectories, unit="traj", desc=f"simulate {made.name}", disable=None,
              file=sys.stderr) as bar:
        simulate_file(record(source, made), schedule, trajectories, out, seed=seed,
                      workers=workers, progress=bar.update)
    with datasets.TrajectoryFile(out) as written:
        points, count = written.num_points, len(written)
    inputs = f"; inputs {_listed(made.input_names)}" if made.input_names else ""
    click.echo(f"wrote {out}: {count} trajectories of {made.name}, {points} points "
               f"(states {_listed(made.state_names)}; observations "
               f"{_listed(made.observation_names)}{inputs}; blocks of "
               f"{block_size(schedule):,})")


def _listed(names: tuple[str, ...], most: int = 8) -> str:
    """``names`` joined, or the first and the last of many with their count."""
    if len(names) <= most:
        return ", ".join(names)
    return f"{names[0]} ... {names[-1]} ({len(names)})"


# the simulate options of the vehicle alone, refused with --system
_VEHICLE_ONLY = ("no_noise", "variant", "layout", "published_positions", "part", "plot")


@click.command()
@click.argument("parts", nargs=-1, required=True,
                type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("--out", "-o", type=click.Path(dir_okay=False, path_type=Path), required=True,
              help="the joined HDF5 file (the one a single 'simulate' writes)")
@click.option("--force", is_flag=True, help="overwrite an existing output file")
@fail_cleanly
@hdf5_writer
@locking("out")
def merge(parts: tuple[Path, ...], out: Path, force: bool) -> None:
    """Join the PARTS written by 'flowbelief simulate --part I/N' into one file (block by
    block, in bounded memory)."""
    # here, not at the top: hdf5 imports torch; --help must not
    from flowbelief.data import hdf5 as datasets
    from flowbelief.vehicle.simulator import merge_parts

    check_outputs([out], force, [(f"part {i}", part) for i, part in enumerate(parts, 1)])
    merge_parts(list(parts), out)
    with datasets.TrajectoryFile(out) as written:
        click.echo(f"wrote {out}: {len(written)} trajectories, {written.num_points} points")


@click.command(name="import")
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
@click.option("--format", "table_format", type=click.Choice([*tables.FORMATS, eth_ucy.FORMAT]),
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
@fail_cleanly
@hdf5_writer
@locking("out")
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
    # here, not at the top: hdf5 imports torch; --help must not
    from flowbelief.data import hdf5 as datasets
    from flowbelief.data.importers import ImportConfig, describe, read_trajectories
    from flowbelief.runs.settings import split_names

    ctx = click.get_current_context()
    if table_format == eth_ucy.FORMAT:
        _import_eth_ucy(ctx, files, out, scenes, force)
        return
    for name, value in (("files", files), ("out", (out,))):
        for path in value:  # as click.Path(dir_okay=False) refused them before eth-ucy
            if path.is_dir():
                raise click.BadParameter(f"File {str(path)!r} is a directory.", ctx=ctx,
                                         param=parameter(ctx, name))
    if obs_cols is None:
        raise click.MissingParameter(ctx=ctx, param=parameter(ctx, "obs_cols"))
    if scenes is not None:
        raise FlowbeliefCLIError("--scenes is for --format eth-ucy")
    if out.exists() and not force:
        raise FlowbeliefCLIError(f"{out} exists; pass --force to overwrite it")
    for file in files:
        if out.resolve() == file.resolve():
            raise FlowbeliefCLIError(f"--out {out} is an input file")
    config = ImportConfig(obs_cols=split_names(obs_cols, "--obs-cols"),
                          state_cols=split_names(state_cols, "--state-cols"),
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


# the import options of CSV and Parquet tables, refused with --format eth-ucy
_TABLE_OPTIONS = ("id_col", "no_id", "time_col", "obs_cols", "state_cols", "delimiter",
                  "min_length", "sort", "relative_time")


def _import_eth_ucy(ctx: click.Context, files: tuple[Path, ...], out: Path,
                    scenes: str | None, force: bool) -> None:
    """``import --format eth-ucy``: every split of the chosen scenes to OUT/SCENE-SPLIT.h5,
    everything read and checked before anything is written (``eth_ucy.read_release``)."""
    from flowbelief.data import hdf5 as datasets  # here: hdf5 imports torch; --help must not

    given = [parameter(ctx, n).opts[-1] for n in _TABLE_OPTIONS
             if ctx.get_parameter_source(n) not in (None, ParameterSource.DEFAULT)]
    if given:
        raise FlowbeliefCLIError(f"{', '.join(given)}: for CSV and Parquet tables, not for "
                                 "--format eth-ucy (its files have fixed columns)")
    if len(files) != 1:
        raise FlowbeliefCLIError(f"--format eth-ucy takes one folder (the release's root or "
                                 f"one scene folder), got {len(files)} paths")
    read = eth_ucy.read_release(files[0], out, scenes, force=force)
    out.mkdir(parents=True, exist_ok=True)
    for target, dataset in read.items():
        meta = dataset.metadata
        gaps = meta["split_at_gaps"]["tracks"]
        datasets.save(dataset, target)
        click.echo(f"wrote {target}: {len(dataset)} trajectories, {dataset.num_points} points "
                   f"({len(meta['files'])} files, {meta['trajectories_read']} pedestrian "
                   f"tracks, {gaps} split at gaps)")

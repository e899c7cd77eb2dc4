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
        except (ValueError, FileNotFoundError, FileExistsError, KeyError) as error:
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
@click.option("--force", is_flag=True, help="overwrite an existing output file")
@_vehicle_options
@_fail_cleanly
def simulate(scenario: str, trajectories: int, seed: int, out: Path, keep_prob: float,
             no_noise: bool, variant: str, layout: str, published_positions: str,
             plot: Path | None, force: bool, **vehicle: float | None) -> None:
    """Simulate SCENARIO (unimodal or bimodal) vehicle trajectories and write them to HDF5."""
    from tqdm import tqdm

    from flowbelief import datasets
    from flowbelief.dynamics import VehicleConfig
    from flowbelief.dynamics import simulate as run_simulation

    for path in (out, plot):
        if path is not None and path.exists() and not force:
            raise FlowbeliefCLIError(f"{path} exists; pass --force to overwrite it")
    overrides = {k: v for k, v in vehicle.items() if v is not None}
    config = VehicleConfig.for_scenario(scenario, variant=variant, keep_prob=keep_prob,
                                        **overrides)
    if no_noise:
        config = config.noise_free()
    with tqdm(total=trajectories, unit="traj", desc=f"simulate {scenario}",
              disable=None, file=sys.stderr) as bar:
        dataset = run_simulation(config, trajectories, seed=seed, progress=bar.update)
    if layout == "published":
        datasets.save_published(dataset, out, positions=published_positions)
    else:
        datasets.save(dataset, out)
    click.echo(f"wrote {out}: {dataset.summary()}")
    if plot is not None:
        from flowbelief.plots import dataset_figure, save_figure

        save_figure(dataset_figure(dataset, title=f"{scenario} dataset"), plot)
        click.echo(f"wrote {plot}")


if __name__ == "__main__":
    main()

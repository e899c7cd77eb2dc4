"""The ``flowbelief`` command line: parse, validate, call the library.

``main`` is the command group; each command lives in the module of its group: ``data``
(``simulate``, ``merge``, ``import``), ``train``, ``runs`` (``evaluate``, ``predict``,
``plot-loss``, ``plot-calibration``, ``export``) and ``experiments`` (``reproduce``,
``benchmark``); ``common`` holds what they share. The modules import the library (and so
torch) inside the commands, so that ``--help`` and a bad option answer at once.
"""

from __future__ import annotations

__all__ = ["main"]

import warnings

import click

from flowbelief import __version__
from flowbelief.cli import data, experiments, runs, train


@click.group(context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.version_option(__version__, prog_name="flowbelief")
def main() -> None:
    """Learn beliefs (distributions over a vehicle's state given its observation history)
    with conditional normalizing flows, and score them against classical filters."""
    shown = warnings.showwarning

    def show(message, category, filename, lineno, file=None, line=None):  # noqa: ANN001, ANN202
        if category.__module__.startswith("flowbelief"):  # ours: one clean line
            click.echo(f"Warning: {message}", err=True)
        else:
            shown(message, category, filename, lineno, file, line)

    warnings.showwarning = show


for _command in (data.simulate, data.merge, data.import_command, train.train, runs.evaluate,
                 experiments.benchmark, experiments.reproduce, runs.predict, runs.plot_loss,
                 runs.plot_calibration, runs.export_command):
    main.add_command(_command)

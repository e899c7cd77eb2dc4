"""What the commands share: the user-facing error, option types, the decorators that turn
library errors into one clean line, stop on a failed HDF5 write and lock the outputs, and
the checks of output paths."""

from __future__ import annotations

__all__ = [
    "SEED",
    "FlowbeliefCLIError",
    "Integer",
    "check_outputs",
    "device_option",
    "fail_cleanly",
    "hdf5_writer",
    "locking",
    "parameter",
    "run_files",
    "threads_option",
]

import functools
import os
import sys
from collections.abc import Callable
from contextlib import ExitStack
from pathlib import Path

import click

from flowbelief.errors import OutputError, write_reason
from flowbelief.limits import MAX_SEED
from flowbelief.locks import exclusive, release_all

Command = Callable[..., object]


class FlowbeliefCLIError(click.ClickException):
    """A user-facing error: printed as ``Error: ...`` with exit status 1, no traceback."""


class Integer(click.IntRange):
    """An integer option in a stated range, written in digits ('1e23' or '10^23' is "not a
    valid integer"; one beyond the range names the option and the range)."""

    name = "integer"


SEED = Integer(0, MAX_SEED)


def fail_cleanly(func: Command) -> Command:
    """Turn the library's ValueErrors (bad data, bad options) into clean CLI errors."""

    @functools.wraps(func)
    def wrapper(*args: object, **kwargs: object) -> object:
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
    if isinstance(error, OSError) and not isinstance(error, OutputError | FileNotFoundError
                                                     | FileExistsError):
        where = getattr(error, "filename", None)
        return f"{where + ': ' if where else ''}{write_reason(error)}"
    message = error.args[0] if error.args else str(error)
    return str(message)


def hdf5_writer(func: Command) -> Command:
    """For commands that write HDF5: while the command runs, a failed write (a full disk)
    ends the process at once with its error line (see
    ``flowbelief.data.hdf5.on_failed_write``); the handler is removed when it returns."""

    @functools.wraps(func)
    def wrapper(*args: object, **kwargs: object) -> object:
        # here, not at the top: data.hdf5 imports torch, which --help must not
        from flowbelief.data.hdf5 import on_failed_write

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


def locking(*names: str) -> Callable[[Command], Command]:
    """Hold an exclusive lock (``flowbelief.locks``) on the paths in the named arguments for
    the whole command: a second command writing one of them is refused ("in use by process
    N"). Under torchrun only rank 0 (the writer) locks."""

    def decorate(func: Command) -> Command:
        @functools.wraps(func)
        def wrapper(*args: object, **kwargs: object) -> object:
            with ExitStack() as stack:
                if os.environ.get("RANK", "0") == "0":
                    for name in names:
                        if kwargs.get(name) is not None:
                            stack.enter_context(exclusive(kwargs[name]))
                return func(*args, **kwargs)

        return wrapper

    return decorate


def parameter(ctx: click.Context, name: str) -> click.Parameter:
    """The parameter of the current command called ``name``."""
    return next(p for p in ctx.command.params if p.name == name)


def run_files(run_dir: Path) -> list[tuple[str, Path]]:
    """The files of ``run_dir`` as ``(what, path)`` inputs for ``files.check_output``."""
    if not run_dir.is_dir():
        return []
    return [(f"a file of the run {run_dir}", path) for path in sorted(run_dir.rglob("*"))
            if path.is_file()]


def check_outputs(paths: list[Path | None], force: bool,
                  inputs: list[tuple[str, Path | None]]) -> None:
    """Refuse, before anything is computed, outputs that are inputs, that are not regular
    files, or that exist without ``--force`` (``files.check_output``)."""
    from flowbelief.files import check_output  # here: files imports torch; --help must not

    for path in paths:
        if path is not None:
            check_output(path, force=force, inputs=inputs)


def _set_threads(ctx: click.Context, param: click.Parameter, value: int | None) -> None:
    if value is not None:
        import torch  # here, not at the top: --help must not import torch

        torch.set_num_threads(value)


threads_option = click.option(
    "--threads", type=click.IntRange(min=1), callback=_set_threads, expose_value=False,
    help="CPU threads for PyTorch [its default: one per core]; give processes that run side "
         "by side (shards) one each, or their threads outnumber the cores and slow them all")

device_option = click.option(
    "--device", default=None, metavar="DEVICE",
    help="where the model computes: cpu, cuda, cuda:N or mps [default: cpu]")

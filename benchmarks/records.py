"""What every benchmark record says about where and how it was made."""

from __future__ import annotations

import argparse
import platform
import time

import torch


def machine() -> dict:
    """The processor, torch's threads, the versions and the time of a measurement."""
    return {"processor": platform.processor() or platform.machine(),
            "cpus": torch.get_num_threads(), "torch": torch.__version__,
            "python": platform.python_version(),
            "date": time.strftime("%Y-%m-%d %H:%M:%S")}


def command(module: str, args: argparse.Namespace, leave_out: tuple[str, ...] = ()) -> str:
    """The command line that reruns ``python -m MODULE`` with the parsed ``args``."""
    options = " ".join(f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items()
                       if k not in leave_out)
    return f"python -m {module} {options}"

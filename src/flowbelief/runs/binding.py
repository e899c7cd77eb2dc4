"""A run's binding to its data file: where the file is, and that it is still the same file.

A run records its data file's absolute path (``config.toml``), the path relative to the run
directory and the file's fingerprint (``data.json``: the seal's SHA-256, see
``flowbelief.data.seal.fingerprint``). Commands that read the run's own data (``evaluate``
without ``--data``, ``train --resume``) find the file by the absolute path, else by the
run-relative one (a moved project), from any working directory, and refuse a file whose
fingerprint differs from the run's, naming the path and both fingerprints, unless told
that the change is intended.
"""

from __future__ import annotations

__all__ = ["DataMismatch", "ForeignFile", "absolute", "binding", "check", "check_key",
           "find", "is_own", "locate", "run_key"]

import dataclasses
import os
from pathlib import Path

from flowbelief.config import RunConfig
from flowbelief.data.seal import fingerprint
from flowbelief.errors import RunError
from flowbelief.files import content_digest


class DataMismatch(RunError):
    """The run's data file is not the file the run was trained on."""


class ForeignFile(RunError):
    """A run's ``model.pt`` or ``checkpoint.pt`` that another run wrote."""


def absolute(config: RunConfig) -> RunConfig:
    """``config`` with ``data.path`` (and any separate split files) made absolute (against
    the current directory, where they were given); unchanged without a path."""
    if not config.data.path:
        return config

    def full(path: str) -> str:
        return str(Path(path).expanduser().resolve()) if path else path

    return dataclasses.replace(config, data=dataclasses.replace(
        config.data, path=full(config.data.path), val_path=full(config.data.val_path),
        test_path=full(config.data.test_path)))


def binding(config: RunConfig, run_dir: Path) -> dict:
    """The entries of ``data.json`` that bind a run to ``config.data.path``."""
    path = Path(config.data.path)
    entries = {"path": str(path),
               "path_from_run": os.path.relpath(path, Path(run_dir).resolve()),
               "fingerprint": fingerprint(path)}
    for split, other in (("val", config.data.val_path), ("test", config.data.test_path)):
        if other:  # a benchmark's own split files
            entries[f"{split}_fingerprint"] = fingerprint(Path(other))
    return entries


def run_key(config: RunConfig, described: dict) -> str:
    """The key of a run started with ``config`` on the data ``described`` (its
    ``binding``): a digest of the settings (the data files' paths aside) and the data
    files' fingerprints. Two runs share it only when they train the same model."""
    settings = config.to_dict()
    for name in ("path", "val_path", "test_path"):
        settings["data"].pop(name, None)
    prints = {k: v for k, v in sorted(described.items()) if k.endswith("fingerprint")}
    return "sha256:" + content_digest({"settings": settings, "data": prints})


def check_key(path: Path, saved: dict, key: str | None) -> None:
    """Refuse ``path`` (a ``model.pt`` or ``checkpoint.pt`` read as ``saved``) unless it
    carries the run's key ``key``; runs from before the key (``key`` None) are not checked.

    Raises:
        ForeignFile: another run's file (or one without a key in a run that has one).
    """
    if key is not None and saved.get("run_key") != key:
        theirs = saved.get("run_key") or "none"
        raise ForeignFile(f"{path}: written by another run (its run key is {theirs}, this "
                          f"run's {key}, in {Path(path).parent / 'data.json'}); copy the "
                          "run's own file back, or retrain it (--force)")


def _candidates(run_dir: Path, config: RunConfig, described: dict) -> list[Path]:
    """Where the run's data file may be: the absolute path, then the run-relative one
    (older runs stored the path as typed: relative to the run directory, then to the
    current one); each place once."""
    given = Path(config.data.path)
    candidates = [given] if given.is_absolute() else [run_dir / given, given]
    if described.get("path_from_run"):
        candidates.append((run_dir / described["path_from_run"]).resolve())
    unique: dict[Path, Path] = {}
    for candidate in candidates:
        unique.setdefault(candidate.resolve(), candidate)
    return list(unique.values())


def is_own(run_dir: Path, config: RunConfig, described: dict, path: Path) -> bool:
    """Whether ``path`` is one of the places the run's own data file is looked for."""
    places = {c.resolve() for c in _candidates(Path(run_dir), config, described)}
    return Path(path).resolve() in places


def locate(run_dir: Path, config: RunConfig, described: dict) -> Path:
    """The run's data file: the first place (``_candidates``) holding a file with the run's
    fingerprint, else the first that holds a file (``check`` then refuses it).

    Raises:
        RunError: no candidate exists; the message says where the path came from and that
            ``--data`` overrides it.
    """
    run_dir = Path(run_dir)
    existing = [c for c in _candidates(run_dir, config, described) if c.is_file()]
    if not existing:
        raise RunError(f"{config.data.path}: no such file (the path comes from "
                       f"{run_dir / 'config.toml'}; --data FILE scores another file, or move "
                       "the data back)")
    then = described.get("fingerprint")
    return next((c for c in existing if not then or fingerprint(c) == then), existing[0])


def find(run_dir: Path, config: RunConfig, described: dict, accept: bool = False
         ) -> tuple[Path, str]:
    """The run's data file (``locate``) and its fingerprint, checked: refused only when no
    place holds the run's file (every place is named).

    Raises:
        RunError: no candidate exists.
        DataMismatch: no candidate has the run's fingerprint and ``accept`` is False.
    """
    run_dir = Path(run_dir)
    path = locate(run_dir, config, described)
    others = [c for c in _candidates(run_dir, config, described)
              if c.is_file() and c.resolve() != path.resolve()]
    return path, check(run_dir, path, described, accept, others)


def check(run_dir: Path, path: Path, described: dict, accept: bool = False,
          others: list[Path] | tuple[Path, ...] = ()) -> str:
    """Check that ``path`` is the file the run was trained on; its fingerprint.

    Runs from before the binding (no fingerprint in ``data.json``) are not checked.

    Args:
        others: the other places looked at (none had the run's file): named in the error.

    Raises:
        DataMismatch: the fingerprints differ and ``accept`` is False.
    """
    now = fingerprint(path)
    then = described.get("fingerprint")
    if then and now != then and not accept:
        nor = "".join(f"; nor is {other} (its fingerprint is {fingerprint(other)})"
                      for other in others)
        raise DataMismatch(
            f"{path}: not the data file {run_dir} was trained on (its fingerprint is {now}, "
            f"the run's {then}){nor}; pass --accept-data-change to use it anyway, or "
            "--data FILE to score another file whole")
    return now

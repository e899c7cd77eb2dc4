"""Finding systems by name, by file and by plugin; their records."""

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from flowbelief.schema import ConfigError
from flowbelief.systems import SystemModelError, from_record, make_system, names, record

FILE_SYSTEM = textwrap.dedent('''
    from __future__ import annotations
    from dataclasses import dataclass
    import torch
    from flowbelief.systems import System, normal_log_prob

    @dataclass
    class RandomWalk(System):
        step_std: float = 0.1
        sensor_std: float = 0.3
        state_names = ("level",)
        observation_names = ("reading",)

        def initial(self, n, generator):
            return torch.randn(n, 1, generator=generator, dtype=torch.float64)

        def transition(self, x, t, dt, generator):
            return x + self.step_std * dt ** 0.5 * torch.randn(
                x.shape, generator=generator, dtype=torch.float64)

        def observe(self, x, t, generator):
            return x + self.sensor_std * torch.randn(x.shape, generator=generator,
                                                     dtype=torch.float64)

        def observation_log_prob(self, z, x, t):
            return normal_log_prob(z, x, self.sensor_std)
''')


@pytest.fixture
def system_file(tmp_path: Path) -> Path:
    path = tmp_path / "walk.py"
    path.write_text(FILE_SYSTEM)
    return path


def test_shipped_names() -> None:
    assert {"pendulum", "bearing-only", "linear-gaussian"} <= set(names())
    assert make_system("pendulum").state_names == ("theta", "omega")


def test_a_file_system_with_parameters_round_trips(system_file: Path) -> None:
    source = f"{system_file}:RandomWalk"
    made = make_system(source, {"step_std": 0.5})
    assert made.system.step_std == 0.5
    entry = record(source, made)
    assert entry["parameters"] == {"step_std": 0.5, "sensor_std": 0.3}
    assert len(entry["sha256"]) == 64
    again = from_record(entry)
    assert again.system == made.system


def test_a_changed_file_warns(system_file: Path) -> None:
    source = f"{system_file}:RandomWalk"
    entry = record(source, make_system(source))
    system_file.write_text(FILE_SYSTEM + "\n# edited\n")
    with pytest.warns(UserWarning, match="changed since the data was made"):
        from_record(entry)


def test_bad_sources_are_named(system_file: Path, tmp_path: Path) -> None:
    with pytest.raises(SystemModelError, match="unknown system 'nope'"):
        make_system("nope")
    with pytest.raises(SystemModelError, match="no such file"):
        make_system(f"{tmp_path / 'missing.py'}:X")
    with pytest.raises(SystemModelError, match="has no 'Other'"):
        make_system(f"{system_file}:Other")
    broken = tmp_path / "broken.py"
    broken.write_text("raise RuntimeError('boom')\n")
    with pytest.raises(SystemModelError, match="failed to import: RuntimeError: boom"):
        make_system(f"{broken}:X")


def test_bad_parameters_are_named() -> None:
    with pytest.raises(ConfigError, match="unknown key.*'speed'"):
        make_system("pendulum", {"speed": 1.0})
    with pytest.raises(ConfigError, match="system.gravity must be of type float"):
        make_system("pendulum", {"gravity": "high"})


def test_plugins_by_entry_point(tmp_path: Path, system_file: Path) -> None:
    """A package that declares the entry point is found by name (in a fresh process with
    the package's metadata on its path)."""
    package = tmp_path / "site"
    (package / "walkpkg").mkdir(parents=True)
    (package / "walkpkg" / "__init__.py").write_text(FILE_SYSTEM)
    info = package / "walkpkg-1.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: walkpkg\nVersion: 1.0\n")
    (info / "entry_points.txt").write_text("[flowbelief.systems]\nwalk = walkpkg:RandomWalk\n")
    code = ("from flowbelief.systems import make_system, names\n"
            "assert 'walk' in names(), names()\n"
            "print(make_system('walk').state_names)\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env={"PYTHONPATH": f"{package}:{':'.join(sys.path)}"}, check=False)
    assert done.returncode == 0, done.stderr
    assert "('level',)" in done.stdout

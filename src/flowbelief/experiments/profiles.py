"""Experiment profiles: the paper's experiments as configuration data (TOML).

A profile names its datasets, evaluation settings, training defaults and a list of runs;
``extends`` takes another profile and applies this one's tables as overrides
(``[overrides.RUN]`` for one run, ``[all_runs]`` for every run). The shipped profiles are
``quick``, ``full`` and ``tiny`` (``src/flowbelief/configs/``); a path to a TOML file works
too. An ``[ablation]`` table (``steps = [{ run = NAME, change = TEXT }, ...]``) names runs
that change one thing at a time; the report shows what each change bought against the
runs' shared reference (their ceiling).
"""

from __future__ import annotations

__all__ = ["AblationStep", "Profile", "RunSpec", "load_profile"]

import tomllib
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path

from flowbelief.config import ConfigError, RunConfig, merge

RUN_KEYS = {"name", "table", "label", "dataset", "published", "seeds", "config", "ceiling",
            "best", "variant", "evaluation", "against"}
ABLATION_KEYS = {"title", "steps"}


@dataclass(frozen=True)
class RunSpec:
    """One model of a profile, trained once per seed."""

    name: str
    table: str
    label: str
    dataset: str
    seeds: tuple[int, ...]
    config: dict
    published: float | None = None
    ceiling: bool = False
    best: bool = False
    variant: str = ""
    evaluation: dict = field(default_factory=dict)
    against: str = ""  # the reference run of its paired gap; default: its table's ceiling

    def run_config(self, data_path: str, seed: int, defaults: dict) -> RunConfig:
        """The run configuration of this run for one seed, on ``data_path``, over ``defaults``
        (the profile's ``[defaults]`` tables: any section of a run configuration)."""
        values = merge(merge(defaults, self.config),
                       {"data": {"path": data_path}, "train": {"seed": seed}})
        try:
            return RunConfig.from_dict(values)
        except ConfigError as error:
            raise ConfigError(f"run {self.name!r}: {error}") from None


@dataclass(frozen=True)
class AblationStep:
    """One step of an ablation: ``run`` is the step before it plus ``change``."""

    run: str
    change: str


@dataclass(frozen=True)
class Profile:
    """A whole experiment: datasets, evaluation settings, runs."""

    name: str
    description: str
    datasets: dict
    evaluation: dict
    defaults: dict
    runs: tuple[RunSpec, ...]
    source: dict = field(default_factory=dict)
    ablation: tuple[AblationStep, ...] = ()
    ablation_title: str = ""

    def run(self, name: str) -> RunSpec:
        """The run called ``name``."""
        for spec in self.runs:
            if spec.name == name:
                return spec
        raise KeyError(name)

    def reference(self, spec: RunSpec) -> RunSpec | None:
        """The run that ``spec``'s paired gap is measured against: the run named by its
        ``against``, else the ceiling of its table (and variant); None if there is none."""
        if spec.ceiling:
            return None
        if spec.against:
            return self.run(spec.against)
        return next((s for s in self.runs if s.ceiling and s.table == spec.table
                     and s.variant == spec.variant), None)


def _read(name_or_path: str | Path) -> dict:
    path = Path(name_or_path)
    if path.suffix == ".toml" or path.is_file():
        if not path.exists():
            raise ConfigError(f"{path}: no such profile file")
        text = path.read_text()
    else:
        shipped = resources.files("flowbelief") / "configs" / f"{name_or_path}.toml"
        if not shipped.is_file():
            raise ConfigError(f"unknown profile {name_or_path!r}; shipped: quick, full, tiny "
                              "(or give a path to a TOML file)")
        text = shipped.read_text()
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise ConfigError(f"profile {name_or_path}: not valid TOML ({error})") from None


def _resolve(values: dict, depth: int = 0) -> dict:
    parent = values.get("profile", {}).get("extends")
    if not parent:
        return values
    if depth > 5:
        raise ConfigError("profiles extend each other too deeply (a cycle?)")
    base = _resolve(_read(parent), depth + 1)
    runs = base.get("runs", [])
    names = {r["name"] for r in runs}
    for name in values.get("overrides", {}):
        if name not in names:
            raise ConfigError(f"[overrides.{name}]: no run named {name!r} in {parent!r}")
    everyone = values.get("all_runs", {})
    merged_runs = []
    for run in runs:
        run = merge(run, everyone)
        run = merge(run, values.get("overrides", {}).get(run["name"], {}))
        merged_runs.append(run)
    out = {key: merge(base.get(key, {}), values.get(key, {}))
           for key in ("profile", "datasets", "evaluation", "defaults", "figures")}
    out["ablation"] = values.get("ablation", base.get("ablation", {}))
    out["profile"].pop("extends", None)
    out["runs"] = merged_runs + values.get("runs", [])
    return out


def load_profile(name_or_path: str | Path) -> Profile:
    """Read a profile (shipped name or TOML path), resolve ``extends``, check every run.

    Raises:
        ConfigError: unknown keys, a missing dataset, or a run whose configuration is wrong.
    """
    values = _resolve(_read(name_or_path))
    datasets = values.get("datasets", {})
    runs = []
    for raw in values.get("runs", []):
        unknown = set(raw) - RUN_KEYS
        if unknown:
            raise ConfigError(f"run {raw.get('name')!r}: unknown keys {sorted(unknown)}")
        if raw.get("dataset") not in datasets:
            raise ConfigError(f"run {raw.get('name')!r}: dataset {raw.get('dataset')!r} is "
                              f"not defined (have {sorted(datasets)})")
        spec = RunSpec(name=raw["name"], table=raw.get("table", ""),
                       label=raw.get("label", raw["name"]), dataset=raw["dataset"],
                       seeds=tuple(raw.get("seeds", [0])), config=raw.get("config", {}),
                       published=raw.get("published"), ceiling=raw.get("ceiling", False),
                       best=raw.get("best", False), variant=raw.get("variant", ""),
                       evaluation=raw.get("evaluation", {}), against=raw.get("against", ""))
        spec.run_config("check.h5", spec.seeds[0], values.get("defaults", {}))
        runs.append(spec)
    names = {spec.name for spec in runs}
    for spec in runs:
        if spec.against and spec.against not in names:
            raise ConfigError(f"run {spec.name!r}: against = {spec.against!r} names no run "
                              f"of the profile")
    meta = values.get("profile", {})
    profile = Profile(name=meta.get("name", str(name_or_path)),
                      description=meta.get("description", ""), datasets=datasets,
                      evaluation=values.get("evaluation", {}),
                      defaults=values.get("defaults", {}), runs=tuple(runs), source=values)
    raw = values.get("ablation", {})
    if not raw:
        return profile
    steps = _ablation_steps(profile, raw)
    return replace(profile, ablation=steps, ablation_title=str(raw.get("title", "")))


def _ablation_steps(profile: Profile, raw: dict) -> tuple[AblationStep, ...]:
    """The ``[ablation]`` table's steps, checked: known keys, at least two steps, each a run
    of the profile (once), all measured against the same reference run."""
    unknown = set(raw) - ABLATION_KEYS
    if unknown:
        raise ConfigError(f"[ablation]: unknown keys {sorted(unknown)} (known: "
                          f"{sorted(ABLATION_KEYS)})")
    items = raw.get("steps", [])
    if not isinstance(items, list) or len(items) < 2:
        raise ConfigError("[ablation]: steps must list at least two runs, "
                          "as [{ run = NAME, change = TEXT }, ...]")
    steps = []
    for item in items:
        if not isinstance(item, dict) or set(item) - {"run", "change"} or "run" not in item:
            raise ConfigError(f"[ablation]: each step is {{ run = NAME, change = TEXT }}, got "
                              f"{item!r}")
        try:
            spec = profile.run(item["run"])
        except KeyError:
            raise ConfigError(f"[ablation]: step {item['run']!r} names no run of the "
                              "profile") from None
        steps.append(AblationStep(run=spec.name, change=str(item.get("change", spec.label))))
    names = [step.run for step in steps]
    if len(set(names)) != len(names):
        raise ConfigError(f"[ablation]: a run is listed twice in {names}")
    references = {step.run: profile.reference(profile.run(step.run)) for step in steps}
    missing = [name for name, ref in references.items() if ref is None]
    if missing:
        raise ConfigError(f"[ablation]: {missing} have no reference run (a ceiling of their "
                          "table, or against = NAME) to measure the steps against")
    if len({ref.name for ref in references.values()}) > 1:
        raise ConfigError("[ablation]: the steps are measured against different reference "
                          f"runs ({ {k: v.name for k, v in references.items()} }); an "
                          "ablation compares them on the same held-out pairs")
    return tuple(steps)

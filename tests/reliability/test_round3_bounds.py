"""Issue #39, round three: the same attempts again, on the bounds of API inputs and numbers.

Each test repeats one attempt of the issue (quoted in its docstring) and checks that it now
ends in a clear error naming the argument, setting or field and its bound, before any memory
is committed: track counts, a doctored streaming state, integer settings, sample counts.
"""

from __future__ import annotations

import json
import math
import resource
import subprocess
import sys
import textwrap

import pytest
import torch
from click.testing import CliRunner

from flowbelief.cli import main
from flowbelief.config import RunConfig
from flowbelief.runs.estimator import load
from flowbelief.runs.pipeline import train_run
from flowbelief.schema import ConfigError
from flowbelief.validation import InputError

from .conftest import tiny_config
from .helpers import assert_clean_cli_failure, time_limit

# the stated bounds (docs/guarantees.md)
MAX_TRACKS = 1_000_000  # tracks of one streaming filter
MAX_DRAWS = 10_000_000  # draws of one sample/rsample/moments call, over the whole batch
MAX_GRID = 4096  # points per side of a belief's density grid
MAX_CONTEXTS = 10_000_000  # contexts of one belief (expand)
MAX_SEED = 2**63 - 1  # every seed setting and --seed option
MAX_ITERATIONS = 10_000_000  # train.iterations and the other step counts

MEMORY = 3 * 2**30  # address space for the subprocesses (torch itself takes about 0.7 GiB)


def _limited_python(code: str, timeout: float = 120) -> dict:
    """Run ``code`` (which prints one JSON line last) under a 3 GiB address-space limit."""

    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (MEMORY, MEMORY))

    result = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True,
                            text=True, timeout=timeout, preexec_fn=limit)
    lines = result.stdout.strip().splitlines()
    assert result.returncode == 0 and lines, (result.returncode, result.stdout, result.stderr)
    return json.loads(lines[-1])


# --- item 3: track counts -------------------------------------------------------------------
def test_item03_track_count_is_bounded(tiny_runs):
    """"Unbounded track counts: `load(run).stream(tracks=10**9)` was killed by the kernel at
    21 GB; under a memory limit it is a bare MemoryError." Now refused before anything is
    allocated, naming `tracks` and the bound, whether the tracks come as a count, a range of
    names or a generator, at creation or through add_tracks."""
    got = _limited_python(f"""
        import json, itertools
        from flowbelief.runs.estimator import load
        estimator = load({str(tiny_runs['history'])!r})
        out = []
        attempts = [lambda: estimator.stream(tracks=10**9),
                    lambda: estimator.stream(tracks=range(10**9)),
                    lambda: estimator.stream(tracks=2).add_tracks(range(2, 10**9)),
                    lambda: estimator.stream(tracks=2).add_tracks(itertools.count(2)),
                    lambda: estimator.stream(tracks={MAX_TRACKS + 1})]
        for attempt in attempts:
            try:
                attempt()
                out.append(["accepted", ""])
            except BaseException as error:
                out.append([type(error).__name__, str(error)])
        print(json.dumps(out))
    """)
    for kind, message in got:
        assert kind == "InputError", got
        assert "tracks" in message and f"{MAX_TRACKS:,}" in message, got


def test_item03_one_past_the_bound_changes_nothing(estimators):
    """The bound counts the tracks a filter holds: adding them one past it is refused and
    leaves the filter as it was; more names within it are still taken."""
    stream = estimators["history"].stream(tracks=3)
    with pytest.raises(InputError, match="tracks"):
        stream.add_tracks(range(3, MAX_TRACKS + 1))
    assert len(stream.tracks) == 3  # unchanged by the refused call
    stream.add_tracks(["a", "b"])
    assert stream.tracks[-2:] == ["a", "b"]


# --- item 11: a doctored streaming state ------------------------------------------------------
def _updated(estimator, tracks=2):  # noqa: ANN001, ANN202
    stream = estimator.stream(tracks=tracks, samples=64)
    stream.update(0.0, [[1.0, 2.0], [1.5, 2.5]])
    stream.update(0.1, [[1.1, 2.1], [1.6, 2.6]])
    return stream


def _doctor(state: dict, key: str, change) -> dict:  # noqa: ANN001
    doctored = dict(state)
    value = state[key]
    doctored[key] = change(value.clone() if isinstance(value, torch.Tensor) else value)
    return doctored


def _at(index, value):  # noqa: ANN001, ANN202
    def change(tensor):  # noqa: ANN001, ANN202
        tensor[index] = value
        return tensor
    return change


RECURRENT_DOCTORINGS = {
    "nan-last": ("last", _at((0, 0), math.nan), "last"),
    "inf-last": ("last", _at((1, 1), math.inf), "last"),
    "nan-clock": ("clock", _at(0, math.nan), "clock"),
    "inf-clock": ("clock", _at(0, math.inf), "clock"),
    "negative-count": ("count", lambda c: torch.tensor([-5, 2]), "count"),
    "count-without-clock": ("clock", lambda c: torch.full((2,), math.nan), "clock|count"),
    "float-count": ("count", lambda c: torch.tensor([2.5, 2.0]), "count"),
    "seen-after-clock": ("seen", _at(0, 5.0), "seen"),
    "nan-seen": ("seen", _at(0, math.nan), "seen"),
    "junk-hidden": ("hidden", lambda h: ["junk"], "hidden"),
    "int-hidden": ("hidden", lambda h: [torch.zeros(h[0].shape, dtype=torch.long)], "hidden"),
    "short-hidden": ("hidden", lambda h: [h[0][:, :-1]], "hidden"),
    "no-hidden": ("hidden", lambda h: [], "hidden"),
    "nan-hidden": ("hidden", lambda h: [h[0].fill_(math.nan)], "hidden"),
    "hidden-not-a-list": ("hidden", lambda h: 7, "hidden"),
    "nan-embedding": ("embedding", _at((0, 0), math.nan), "embedding"),
    "string-clock": ("clock", lambda c: "soon", "clock"),
    "junk-tracks": ("tracks", lambda t: [0, 0], "tracks"),
    "track-name-object": ("tracks", lambda t: [0, 1.5], "tracks"),
    "tracks-not-a-list": ("tracks", lambda t: 2, "tracks"),
    "last-time-not-seen": ("last", _at((0, 2), 7.0), "last"),
}


@pytest.mark.parametrize("case", sorted(RECURRENT_DOCTORINGS))
def test_item11_doctored_recurrent_state_is_refused(estimators, case):
    """"A doctored streaming state is accepted: NaN in the state's last observation, a NaN
    clock and count = -5 load, and the next update returns a NaN mean; a junk hidden state
    is a raw TypeError." Every field is now checked (finite clock and last observation, a
    non-negative count consistent with the clock, hidden tensors of this model's shapes and
    floating dtype): an InputError naming the field, the filter left as it was."""
    estimator = estimators["history"]
    state = _updated(estimator).state_dict()
    key, change, field = RECURRENT_DOCTORINGS[case]
    fresh = _updated(estimator)
    before = fresh.state_dict()
    with pytest.raises(InputError, match=field):
        fresh.load_state_dict(_doctor(state, key, change))
    after = fresh.state_dict()
    assert after["tracks"] == before["tracks"] and torch.equal(after["last"], before["last"])
    belief = fresh.update(0.2, [[1.2, 2.2], [1.7, 2.7]])
    assert torch.isfinite(belief.mean).all()


def test_item11_a_missing_field_is_named(estimators):
    """The same attempt with a field deleted: named, not a KeyError."""
    state = _updated(estimators["history"]).state_dict()
    for key in ("clock", "count", "seen", "hidden", "last", "embedding", "tracks"):
        doctored = {k: v for k, v in state.items() if k != key}
        with pytest.raises(InputError, match=key):
            estimators["history"].stream(tracks=2).load_state_dict(doctored)


def test_item11_an_untouched_state_still_loads(estimators):
    """The checks refuse doctored states only: a saved and reloaded state restores the same
    beliefs, including a track never updated and one reset."""
    stream = estimators["history"].stream(tracks=3, samples=64)
    stream.update(0.0, [1.0, 2.0], track=0)
    stream.update(0.1, [[1.1, 2.1], [3.0, 4.0]], track=[0, 2])
    stream.update(0.2, None, track=0)
    stream.reset(2)
    restored = estimators["history"].stream(tracks=1, samples=64)
    restored.load_state_dict(stream.state_dict())
    assert restored.count() == [2, 0, 0]
    a = stream.update(0.3, [1.2, 2.2], track=0)
    b = restored.update(0.3, [1.2, 2.2], track=0)
    assert torch.equal(a.mean, b.mean)


def test_item11_state_is_keyed_to_its_model(estimators):
    """Per the Reuse rule the state is keyed by the model that produced it: a state of
    another model is refused in one line saying so (both fingerprints named)."""
    state = _updated(estimators["history"]).state_dict()
    other = estimators["known"].stream(tracks=2)
    with pytest.raises(InputError, match="another model") as error:
        other.load_state_dict(state)
    message = str(error.value)
    assert "\n" not in message and state["model"][:12] in message
    assert other.fingerprint()[:12] in message


@pytest.fixture(scope="module")
def windowed(tiny_data, tmp_path_factory):
    """A filter of a windowed MLP model (its state holds the histories themselves)."""
    run = tmp_path_factory.mktemp("windowed") / "run"
    train_run(tiny_config(tiny_data["bimodal"], {"kind": "history", "window": 3}, "mlp",
                          iterations=2), run, progress=False)
    return load(run)


def _list_at(index, tensor_change):  # noqa: ANN001, ANN202
    def change(tensors):  # noqa: ANN001, ANN202
        tensors = [t.clone() for t in tensors]
        tensors[index] = tensor_change(tensors[index])
        return tensors
    return change


WINDOWED_DOCTORINGS = {
    "nan-observation": ("observations", _list_at(0, _at((0, 0), math.nan)), "observations"),
    "huge-observation": ("observations", _list_at(0, _at((0, 0), 1e300)), "observations"),
    "wrong-columns": ("observations", _list_at(0, lambda o: o[:, :1]), "observations"),
    "nan-time": ("times", _list_at(0, _at(0, math.nan)), "times"),
    "unsorted-times": ("times", _list_at(0, lambda t: t.flip(0)), "times"),
    "last-time-not-seen": ("times", _list_at(0, _at(-1, 0.15)), "times|seen"),
    "too-long": ("times", _list_at(0, lambda t: torch.arange(9.0) - 9), "times"),
    "junk-times": ("times", lambda t: ["junk", "junk"], "times"),
    "count-disagrees": ("count", lambda c: torch.tensor([1, 2]), "count"),
}


@pytest.mark.parametrize("case", sorted(WINDOWED_DOCTORINGS))
def test_item11_doctored_windowed_state_is_refused(windowed, case):
    """The same attempt on a windowed model's state (its kept times and observations):
    refused naming the field; an untouched one loads."""
    state = _updated(windowed).state_dict()
    key, change, field = WINDOWED_DOCTORINGS[case]
    fresh = windowed.stream(tracks=2, samples=64)
    with pytest.raises(InputError, match=field):
        fresh.load_state_dict(_doctor(state, key, change))
    fresh.load_state_dict(state)
    assert fresh.count() == [2, 2]


# --- item 19: integer settings ----------------------------------------------------------------
def test_item19_a_huge_seed_names_the_setting(tmp_path, tiny_data):
    """"`--set train.seed=18446744073709551616` ... print "Overflow when unpacking long long"
    naming no option." Now one Error line naming train.seed and its range."""
    with time_limit(60):
        result = CliRunner().invoke(main, [
            "train", "--data", str(tiny_data["bimodal"]), "--conditioner", "gru",
            "--iterations", "2", "--batch-size", "16", "--threads", "1", "-q",
            "--set", "train.seed=18446744073709551616", "--out", str(tmp_path / "run")])
    assert_clean_cli_failure(result, r"train\.seed", f"{MAX_SEED:,}")
    assert "Overflow" not in result.output
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("key", ["train.seed", "data.split_seed", "model.flow.seed"])
def test_item19_every_seed_fits_what_torch_and_numpy_take(key):
    """The same attempt on every seed of a configuration (the flow's own seed too)."""
    section, *inner, name = key.split(".")
    values: dict = {}
    node = values.setdefault(section, {})
    for part in inner:
        node = node.setdefault(part, {})
    node[name] = 2**64
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        RunConfig.from_dict(values)
    node[name] = MAX_SEED
    assert RunConfig.from_dict(values)  # the bound itself is a valid seed


@pytest.mark.parametrize("text", ["100000000000000000000000", "10000001", "10^23", "1e23"])
def test_item19_iterations_are_bounded(tmp_path, tiny_data, text):
    """"`--set train.iterations=10^23` trains forever." Every spelling is refused before
    training starts, naming train.iterations (and the bound, or that it is not an integer
    written in digits)."""
    with time_limit(60):
        result = CliRunner().invoke(main, [
            "train", "--data", str(tiny_data["bimodal"]), "--conditioner", "gru",
            "--batch-size", "16", "--threads", "1", "-q",
            "--set", f"train.iterations={text}", "--out", str(tmp_path / "run")])
    assert_clean_cli_failure(result, r"train\.iterations")
    if text.isdigit():
        assert f"{MAX_ITERATIONS:,}" in result.output
    else:
        assert "digits" in result.output
    assert not (tmp_path / "run").exists()


def test_item19_other_integer_settings_have_ranges():
    """Every integer setting of [train] and [data] has a stated range (a huge one is
    refused by name), and anything else an integer setting holds fits in 64 bits."""
    huge = 10**23
    for section, name in [("train", "eval_every"), ("train", "log_every"),
                          ("train", "warmup"), ("train", "patience"), ("train", "max_skips"),
                          ("train", "val_size"), ("data", "cache_blocks"),
                          ("data", "round_iterations"), ("data", "block_trajectories"),
                          ("model", "conditioner"), ("task", "horizon")]:
        value = {"hidden": huge} if name == "conditioner" else huge
        with pytest.raises(ConfigError, match=rf"{section}\.{name}"):
            RunConfig.from_dict({section: {name: value}})


def test_item19_benchmark_seed_is_bounded(tmp_path):
    """"`benchmark --seed 1e23` print[s] "Overflow when unpacking long long" naming no
    option." Now refused by click itself, naming --seed: an integer in digits, at most
    2**63 - 1."""
    for text in ["100000000000000000000000", str(MAX_SEED + 1), "1e23"]:
        result = CliRunner().invoke(main, ["benchmark", "eth-ucy", str(tmp_path), "--out",
                                           str(tmp_path / "out"), "--seed", text])
        assert result.exit_code == 2, result.output
        assert "--seed" in result.output and "Traceback" not in result.output
        assert ("not a valid integer" in result.output if "e" in text
                else f"{MAX_SEED}" in result.output), result.output


# --- item 20: sample counts -------------------------------------------------------------------
def test_item20_sample_counts_are_bounded(estimators):
    """"`belief.sample(10**12)` raises a raw allocator error." Every entry point that takes
    a count (sample and rsample, their sample_shape's product, moments(n), a belief's own
    Monte-Carlo size, the grids of grid/hpd_area/modes, expand) is bounded and checked
    before allocating: an InputError naming the argument and the bound."""
    estimator = estimators["history"]
    belief = estimator.belief([0.0, 0.1], [[1.0, 2.0], [1.1, 2.1]], samples=64)
    attempts = {
        "sample_shape": [lambda: belief.sample(10**12), lambda: belief.sample((10**6, 10**6)),
                         lambda: belief.rsample(10**12), lambda: belief.sample((10**30,)),
                         lambda: belief.sample((0, 10**30)),
                         lambda: belief.sample(MAX_DRAWS + 1)],
        "samples": [lambda: belief.moments(10**12), lambda: belief.entropy(10**12),
                    lambda: estimator.belief([0.0], [[1.0, 2.0]], samples=10**12),
                    lambda: estimator.stream(samples=10**12)],
        "grid": [lambda: belief.grid((0, 1), (0, 1), n=10**6),
                 lambda: belief.hpd_area(0.5, (0, 1), (0, 1), n=10**6),
                 lambda: belief.modes(n=MAX_GRID + 1)],
        "batch": [lambda: belief.expand((10**7, 10**7)),
                  lambda: belief.expand((MAX_CONTEXTS + 1,))],
    }
    for name, calls in attempts.items():
        for call in calls:
            with time_limit(10), pytest.raises(InputError, match=name) as error:
                call()
            assert "at most" in str(error.value), error.value


def test_item20_many_contexts_times_samples_is_bounded(estimators):
    """The bound counts the draws of one call over the whole batch (draws x contexts): a
    belief over many contexts refuses its Monte-Carlo moments when they would exceed it,
    and within it everything still works."""
    stream = estimators["history"].stream(tracks=4, samples=64)
    belief = stream.update(0.0, [[1.0, 2.0]] * 4)
    wide = belief.expand((MAX_DRAWS // (64 * 4) + 1, 4))
    with pytest.raises(InputError, match="samples"):
        wide.mean  # noqa: B018
    assert belief.sample(10).shape == (10, 4, 2)
    assert torch.isfinite(belief.mean).all()


def test_item20_predict_samples_is_bounded(tiny_runs, tmp_path):
    """The same attempt through the command line: `predict --samples 10**12` names the
    option and the bound (click's own range check), writes nothing."""
    history = tmp_path / "h.csv"
    history.write_text("time,obs_x,obs_y\n0.0,1.0,2.0\n0.1,1.1,2.1\n")
    for samples in (10**12, MAX_DRAWS + 1):
        result = CliRunner().invoke(main, ["predict", str(tiny_runs["history"]), "--history",
                                           str(history), "--samples", str(samples), "--out",
                                           str(tmp_path / "s.csv")])
        assert result.exit_code == 2, result.output
        assert "--samples" in result.output and f"{MAX_DRAWS}" in result.output
        assert "Traceback" not in result.output
        assert not (tmp_path / "s.csv").exists()


def test_the_stated_bounds_are_the_library_s():
    """The numbers this file (and docs/guarantees.md) states are the ones the code uses."""
    from flowbelief import config, validation

    assert (validation.MAX_TRACKS, validation.MAX_DRAWS, validation.MAX_GRID,
            validation.MAX_CONTEXTS, validation.MAX_SEED, config.MAX_ITERATIONS) == (
        MAX_TRACKS, MAX_DRAWS, MAX_GRID, MAX_CONTEXTS, MAX_SEED, MAX_ITERATIONS)

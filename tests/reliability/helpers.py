"""Shared pieces of the reliability suite: hypothesis settings, input strategies, a time
limit for calls that must never hang, and checks that an error is a clean one."""

from __future__ import annotations

import contextlib
import re
import signal

import numpy as np
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

# deterministic in CI: derandomized, no example database, no deadline (the first call of a
# torch model is slow); a small number of examples keeps each test around a second or two
RELIABLE = settings(max_examples=30, deadline=None, derandomize=True, database=None,
                    suppress_health_check=list(HealthCheck), print_blob=True)


def examples(n: int) -> settings:
    return settings(RELIABLE, max_examples=n)


class Hang(BaseException):  # noqa: N818 - not an Exception: no ``except Exception`` stops it
    """A call that should have returned long ago."""


@contextlib.contextmanager
def time_limit(seconds: float):  # noqa: ANN201
    """Raise ``Hang`` in the main thread if the block runs longer than ``seconds``."""

    def alarm(signum, frame):  # noqa: ANN001, ANN202
        raise Hang(f"still running after {seconds} s")

    previous = signal.signal(signal.SIGALRM, alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def assert_clean_cli_failure(result, *patterns: str) -> None:
    """A click ``Result`` that failed the way a user should see it: a non-zero exit, an
    ``Error:`` line, no traceback, and every regex in ``patterns`` in the output."""
    output = result.output
    assert result.exit_code != 0, output
    assert result.exception is None or isinstance(result.exception, SystemExit), (
        f"uncaught {type(result.exception).__name__}: {result.exception}\n{output}")
    assert "Traceback" not in output, output
    assert "Error" in output, output
    for pattern in patterns:
        assert re.search(pattern, output, re.IGNORECASE), (pattern, output)


# --- strategies ------------------------------------------------------------------------------
EXTREMES = [0.0, -0.0, 1e-30, -1e-30, 1e30, -1e30, 1e300, -1e300, 5e-324, 3.5e38,
            float("nan"), float("inf"), float("-inf")]

numbers = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.sampled_from(EXTREMES),
                    st.integers(-10**6, 10**6))
finite_magnitudes = st.sampled_from([1e-30, 1e-10, 1e-3, 1.0, 1e3, 1e6, 1e10, 1e30])


def any_arrays(max_dims: int = 3, max_side: int = 5) -> st.SearchStrategy:
    """Arrays of any shape (size 0 included) and any dtype, with NaN, inf and extremes."""
    dtypes = st.one_of(hnp.floating_dtypes(), hnp.integer_dtypes(), hnp.boolean_dtypes(),
                       hnp.complex_number_dtypes(), st.just(np.dtype("U3")))
    shapes = hnp.array_shapes(min_dims=0, max_dims=max_dims, min_side=0, max_side=max_side)
    return hnp.arrays(dtypes, shapes)


junk = st.one_of(st.none(), st.text(max_size=5), st.booleans(), numbers,
                 st.lists(st.one_of(numbers, st.text(max_size=2)), max_size=4),
                 st.lists(st.lists(numbers, max_size=3), max_size=3),
                 st.dictionaries(st.text(max_size=3), numbers, max_size=2))


@st.composite
def histories(draw, observation_dim: int = 2, max_length: int = 8):  # noqa: ANN001, ANN201
    """Well-formed histories (increasing times, right columns) at any magnitude, and their
    near misses: unsorted or repeated times, wrong column counts, NaN and inf, one point."""
    length = draw(st.integers(0, max_length))
    scale = draw(finite_magnitudes)
    steps = draw(hnp.arrays(np.float64, length,
                            elements=st.floats(0.05, 2.0)))
    times = np.cumsum(steps) * draw(st.sampled_from([1.0, scale]))
    columns = draw(st.sampled_from([observation_dim] * 4 + [0, 1, 3]))
    observations = draw(hnp.arrays(np.float64, (length, columns),
                                   elements=st.floats(-50, 50))) * scale
    flaw = draw(st.sampled_from(["none"] * 4 + ["unsorted", "repeat", "nan", "inf"]))
    if length >= 2 and flaw == "unsorted":
        times = times[::-1].copy()
    elif length >= 2 and flaw == "repeat":
        times[1] = times[0]
    elif length and columns and flaw in ("nan", "inf"):
        observations[draw(st.integers(0, length - 1)), 0] = np.nan if flaw == "nan" else np.inf
    return times, observations

"""Checks shared by the CLI tests: run a command in-process as a user would and read what it printed."""

from __future__ import annotations

import io
from collections.abc import Callable
from contextlib import redirect_stderr, redirect_stdout

from hypothesis import strategies as st

from lanechange.cli import run_cli


def refusal(main: Callable[[list[str] | None], int], argv: list[str]) -> str:
    """Run ``main`` through ``run_cli``; assert it exits 2 with exactly one line on stderr and no
    traceback, and return that line."""
    err, out = io.StringIO(), io.StringIO()
    code = None
    with redirect_stderr(err), redirect_stdout(out):
        try:
            run_cli(main, argv)
        except SystemExit as exc:
            code = exc.code
    text = err.getvalue()
    lines = [line for line in text.splitlines() if line.strip()]
    assert code == 2, f"{argv}: exit {code}, stderr:\n{text}"
    assert "Traceback" not in text, text
    assert len(lines) == 1, f"{argv}: expected one line, got:\n{text}"
    return lines[0]


def not_a_number() -> st.SearchStrategy[str]:
    """Strings that are not numbers at all."""
    return st.sampled_from(["", "abc", "1x", "--", "1e", "0x1g", "one"])


def ints_below(low: int) -> st.SearchStrategy[str]:
    """Integer arguments that are invalid because they are below ``low``, and non-integers."""
    return st.one_of(st.integers(max_value=low - 1, min_value=-(10**12)).map(str), not_a_number(), st.sampled_from(["1.5", "nan"]))


def bad_positive_floats() -> st.SearchStrategy[str]:
    """Float arguments that are invalid where a finite number > 0 is needed."""
    return st.one_of(
        st.floats(max_value=0.0, allow_nan=False, allow_infinity=False).map(repr),
        st.sampled_from(["nan", "inf", "-inf", "NaN"]),
        not_a_number(),
    )

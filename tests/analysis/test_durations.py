"""analysis.durations: one formatter for every command and the report (format_duration), one
parser for every command-line budget (parse_duration)."""

from __future__ import annotations

import numpy as np
import pytest

from analysis.durations import format_duration, parse_duration
from analysis.errors import InputError
from rig import plans


@pytest.mark.parametrize("seconds, text", [
    (0, "0.0 s"), (12.34, "12.3 s"), (59.94, "59.9 s"),
    (59.96, "1 min 00 s"), (60, "1 min 00 s"), (184, "3 min 04 s"), (3599.4, "59 min 59 s"),
    (3599.6, "1 h 00 min 00 s"), (7503, "2 h 05 min 03 s"), (36.0 * 3600, "36 h 00 min 00 s"),
    (-75, "-1 min 15 s"), (-2.5, "-2.5 s"),
    (float("inf"), "inf"), (float("-inf"), "-inf"),
    (None, "\u2013"), (float("nan"), "\u2013"), ("soon", "\u2013"),
    (np.float32(90.0), "1 min 30 s"), (np.int64(3600), "1 h 00 min 00 s"),
])
def test_formats(seconds, text):
    assert format_duration(seconds) == text


def test_the_plans_use_the_same_formatter():
    assert plans.format_duration is format_duration


@pytest.mark.parametrize("text,seconds", [("45m", 2700), ("2h", 7200), ("1h30m", 5400),
                                          ("5400s", 5400), ("90", 90), ("1.5h", 5400)])
def test_budget_parsing(text, seconds):
    assert parse_duration(text) == pytest.approx(seconds)


@pytest.mark.parametrize("text", ["", "soon", "-5m", "0s", "5x", "m", "1h-3m"])
def test_bad_budgets_are_input_errors(text):
    with pytest.raises(InputError, match="--budget"):
        parse_duration(text)


def test_a_bad_duration_names_the_option_it_came_from():
    with pytest.raises(InputError, match="^--budget-per-robot: expected a duration"):
        parse_duration("soon", "--budget-per-robot")

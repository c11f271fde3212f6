"""The FIL benchmark's summary of repeated lockstep runs (the runs themselves are the benchmark's)."""

from __future__ import annotations

import pytest

from benchmarks.fil import _median_run, _range, lockstep_rtf


def _run(repeat: int, rtf: float | None) -> dict[str, object]:
    return {"repeat": repeat, "mission_realtime_factor": rtf}


def test_the_figure_is_the_median_run_of_an_odd_count() -> None:
    runs = [_run(0, 12.9), _run(1, 8.1), _run(2, 10.4)]
    assert _median_run(runs)["repeat"] == 2


def test_an_even_count_takes_the_lower_middle_run_and_a_failed_run_is_the_slowest() -> None:
    # a failed run has no factor: it ranks below every run that finished, so it pulls the median down
    runs = [_run(0, 11.0), _run(1, None), _run(2, 14.0), _run(3, 9.0)]
    assert _median_run(runs)["repeat"] == 3
    assert _median_run([_run(0, None), _run(1, None), _run(2, 15.0)])["repeat"] in (0, 1)
    assert _median_run([]) == {}


def test_range_skips_missing_figures() -> None:
    assert _range([9.5, None, 12.25, 10.0]) == [9.5, 12.25]
    assert _range([None]) == [None, None]


def test_repeats_below_one_are_refused(tmp_path: object) -> None:
    with pytest.raises(ValueError, match="repeats must be >= 1"):
        lockstep_rtf(40.0, tmp_path, repeats=0)  # type: ignore[arg-type]

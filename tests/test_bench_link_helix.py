"""The link-helix benchmark's servo-gap figure on a made-up truth log (the runs are the benchmark's)."""

from __future__ import annotations

import json
import math
from pathlib import Path

from benchmarks.link_helix import servo_gap_share, summarise
from protocol.vehicle import load_vehicle


def test_servo_gap_counts_armed_steps_with_a_servo_beyond_one_slew_step(tmp_path: Path) -> None:
    servo = load_vehicle().servo  # its trim and reversal are in the PWM below
    n = len(servo.trim_us)
    step = servo.slew_rate_rad_s / 20.0

    def line(cmd: list[float], actual: list[float]) -> str:
        pwm = [servo.pwm_from_angle(i, a) for i, a in enumerate(cmd)]
        return json.dumps({"servo_pwm_us": pwm, "angle_rad": actual})

    zero = [0.0] * n
    moved = [0.3] + [0.0] * (n - 1)
    rows = [
        line(zero, [0.5] * n),  # neutral pulses everywhere: not armed, left out whatever the angles
        line(moved, moved),  # armed, at the command
        line(moved, [0.3 - 0.5 * step] + [0.0] * (n - 1)),  # half a step behind: no gap
        line(moved, [0.3 - 1.5 * step] + [0.0] * (n - 1)),  # a step and a half behind: a gap
        line([-0.3] * n, [-0.3] * (n - 1) + [-0.3 + 2.0 * step]),  # the last servo behind: a gap
    ]
    path = tmp_path / "truth.jsonl"
    path.write_text("\n".join(rows) + "\n")
    assert servo_gap_share(path, servo, step) == 2 / 4


def test_servo_gap_of_a_log_never_armed_is_nan(tmp_path: Path) -> None:
    servo = load_vehicle().servo
    n = len(servo.trim_us)
    pwm = [servo.pwm_from_angle(i, 0.0) for i in range(n)]
    path = tmp_path / "truth.jsonl"
    path.write_text(json.dumps({"servo_pwm_us": pwm, "angle_rad": [0.0] * n}) + "\n")
    assert math.isnan(servo_gap_share(path, servo, 0.35))


def _row(clean: float, impaired: float, impaired_error: str | None = None) -> dict:
    run = lambda rmse, err=None: {"rmse_total": rmse, "error": err, "servo_gap_share": 0.1}  # noqa: E731
    return {"clean": run(clean), "impaired": run(impaired, impaired_error), "ratio": impaired / clean}


def test_an_impaired_run_stopped_early_counts_as_an_infinite_error_for_the_target() -> None:
    rows = [_row(1.0, 1.5), _row(1.0, 1.8), _row(1.0, 1.9), _row(1.0, 0.1, "oat-gcs exit code 3: link lost")]
    s = summarise(rows, issue_set=True)
    assert s["runs_ok"] == 3 and s["runs_failed"] == {"clean": 0, "impaired": 1}
    assert s["ratio_of_medians"] == 1.8  # the completed pairs only: the stopped run's 0.1 is not in it
    assert s["ratio_of_medians_failed_as_inf"] == (1.8 + 1.9) / 2  # its error counted as the worst
    assert s["target_met"] is True
    rows[1] = _row(1.0, 2.5)
    assert summarise(rows, issue_set=True)["target_met"] is False  # median (1.9 + 2.5) / 2 > 2
    half = [_row(1.0, 1.5), _row(1.0, 0.1, "stopped"), _row(1.0, 0.1, "stopped")]
    s = summarise(half, issue_set=True)
    assert s["ratio_of_medians_failed_as_inf"] is None and s["target_met"] is False
    assert summarise(rows, issue_set=False)["target_met"] is None  # not the issue's radio: no verdict

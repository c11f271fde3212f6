"""The helix over an impaired radio against a clean one, over several seeds (issue 6).

``python -m benchmarks.link_helix --json [--seeds 0 1 2 3 4] [--gcs-arg=--predict]``.

Issue 6 asks that with 5 % loss, 30 ms latency and a bit error rate of 1e-5 on the wireless
link the helix stays within 2x the clean run's RMSE. One pair of real-time runs says little:
on one machine the ratio of a single seed spans 1.9-4.4x (docs/controller.md, "Tuning for the
estimated state"). This runs, per seed, the clean run (the baseline, measured in the same
invocation) and then the impaired one, through ``oat-hil up``'s launcher (three processes, pty
links, the vlink relay for the impaired radio), one at a time, and prints:

- per seed: truth RMSE (total and per DOF) of both, their ratio, the GCS's losses and CRC errors;
- the medians of both and the ratio of the medians over the pairs that completed, and the range of
  the per-seed ratios; the target is judged on ``ratio_of_medians_failed_as_inf``, where an
  impaired run in which oat-gcs stopped early (``runs_failed``) counts as an infinite error;
- the servo gap: the share of the plant's armed steps where a servo's commanded angle is more
  than one control period's slew from its actual angle (from the truth log's ``servo_pwm_us``
  and ``angle_rad``): a lost setpoint leaves a servo a step behind the allocator's belief.

``--gcs-arg`` passes options to oat-gcs in both runs (a variant measured against itself);
``--loss``, ``--loss-unit`` (whole MAVLink frames, the default, or ``block``: 64-byte blocks of
the stream, ``--loss-block``), ``--latency-ms``, ``--ber`` and ``--impair`` (which way) change the
impaired run's radio (one impairment alone: the others 0); the 2x target is reported for the
issue's set only (with either loss unit, which the JSON names).
Real-time figures move with the machine's load: the load average is printed with them.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from hil.launcher import IMPAIRED_DIRECTIONS, UpConfig, run_up
from hil.vlink import LOSS_UNITS
from protocol.errors import OatError
from protocol.scenario import DOF_NAMES, load_scenario
from protocol.vehicle import ServoMap, load_vehicle

#: the issue's impairments (issue 6, "Must show"): its 5 % loss as whole MAVLink frames, as a
#: SiK-style radio (DESIGN section 5) with MAVLink framing on loses them (docs/hil.md, "Loss
#: granularity"); ``--loss-unit block`` loses 64-byte blocks of the stream instead (AIR_BLOCK_BYTES),
#: the harsher model used before 2026-12-25: 8-10 % of the frames, and cut ones
IMPAIRED: dict[str, Any] = {"loss": 0.05, "loss_unit": "mavlink", "latency_s": 0.030, "ber": 1e-5}
AIR_BLOCK_BYTES = 64
TARGET_RATIO = 2.0
HELIX_S = 12.0  # the tests' duration (tests/test_split_system.py)


def servo_gap_share(truth_path: Path, servo: ServoMap, slew_step_rad: float) -> float:
    """Share of the armed plant steps with a servo commanded more than ``slew_step_rad`` from its angle.

    The command is the angle the servo's PWM at the plant asks for (``ServoMap.angle_from_pwm``:
    trim and reversal included), the angle the plant's slew-limited servo state; steps with every
    servo at the neutral pulse (not armed yet, failsafe) are left out.
    """
    neutral_us = [servo.pwm_from_angle(i, 0.0) for i in range(len(servo.trim_us))]
    gaps = 0
    armed = 0
    with truth_path.open(encoding="utf-8") as f:
        for line in f:
            try:
                r = json.loads(line)
            except json.JSONDecodeError:  # a torn last line (a run ended at its timeout)
                continue
            pwm, ang = r.get("servo_pwm_us"), r.get("angle_rad")
            if pwm is None or ang is None or all(p == n for p, n in zip(pwm, neutral_us, strict=True)):
                continue
            armed += 1
            if any(
                a is not None and abs(servo.angle_from_pwm(i, p) - a) > slew_step_rad  # null: not finite
                for i, (p, a) in enumerate(zip(pwm, ang, strict=True))
            ):
                gaps += 1
    return gaps / armed if armed else math.nan


def _one(work: Path, name: str, seed: int, duration_s: float, gcs_args: tuple[str, ...],
         impairments: dict[str, float] | None) -> dict[str, Any]:  # fmt: skip
    extra: dict[str, Any] = dict(impairments or {})
    s = run_up(UpConfig(log_dir=work / name, mission="helix", duration_s=duration_s, seed=seed, plot=False,
                        timeout_s=duration_s * 10 + 60.0, gcs_args=gcs_args, **extra))  # fmt: skip
    code = s.get("gcs_exit_code")
    out: dict[str, Any] = {"error": s.get("error"), "gcs_exit_code": code, "gcs_reason": s.get("gcs_reason")}
    if out["error"] is None and code != 0:
        # oat-gcs stopped before the mission's end (the link lost, the board disarmed): its RMSE
        # covers a shorter run; it is left out of ratio_of_medians and counts as an infinite error
        # in ratio_of_medians_failed_as_inf (it was counted as it stood before 2026-12-25)
        out["error"] = f"oat-gcs exit code {code}: {s.get('gcs_reason')}"
    rmse = s.get("rmse") or {}
    out["rmse_total"] = rmse.get("total")
    out["rmse"] = {k: rmse.get(k) for k in DOF_NAMES}
    codec = (s.get("link") or {}).get("gcs_codec") or {}
    out["lost"] = codec.get("lost")
    out["crc_errors"] = codec.get("crc_errors")
    # the board's frames lost on the downlink, as the GCS's capture counts them (sequence gaps)
    sources = ((s.get("link") or {}).get("gcs_tlog") or {}).get("rx_by_source") or {}
    out["board_loss_ratio"] = (sources.get("1/1") or {}).get("loss_ratio")
    out["truth_path"] = str(work / name / "truth.jsonl")
    return out


def summarise(rows: list[dict[str, Any]], issue_set: bool) -> dict[str, Any]:
    """The medians, ratios and target verdict of the per-seed rows (``{"clean", "impaired", "ratio"}``)."""
    out: dict[str, Any] = {}
    ok = [
        r
        for r in rows
        if r["ratio"] is not None and r["clean"]["error"] is None and r["impaired"]["error"] is None
    ]
    out["runs_ok"] = len(ok)
    if ok:
        med_c = statistics.median(r["clean"]["rmse_total"] for r in ok)
        med_i = statistics.median(r["impaired"]["rmse_total"] for r in ok)
        ratios = [r["ratio"] for r in ok]
        out["median_rmse_clean"] = med_c
        out["median_rmse_impaired"] = med_i
        out["ratio_of_medians"] = med_i / med_c
        out["seed_ratio_min"], out["seed_ratio_max"] = min(ratios), max(ratios)
        out["servo_gap_share_median"] = {
            k: statistics.median(r[k]["servo_gap_share"] for r in ok) for k in ("clean", "impaired")
        }
    # An impaired run that stopped early is the worst outcome, not a missing one: leaving it out
    # biases the medians low, so the target is judged with it counted as an infinite error
    # (a pair whose clean run failed has no baseline and stays out).
    based = [r for r in rows if r["clean"]["error"] is None and r["clean"]["rmse_total"]]
    out["runs_failed"] = {k: sum(r[k]["error"] is not None for r in rows) for k in ("clean", "impaired")}
    if based:
        worst = [r["impaired"]["rmse_total"] if r["impaired"]["error"] is None else math.inf for r in based]
        med_c_all = statistics.median(r["clean"]["rmse_total"] for r in based)
        judged = statistics.median(worst) / med_c_all
        # None when half the impaired runs or more stopped early (strict JSON has no infinity)
        out["ratio_of_medians_failed_as_inf"] = judged if math.isfinite(judged) else None
        out["target_ratio"] = TARGET_RATIO
        # the target is the issue's, for the issue's impairments only
        out["target_met"] = bool(judged <= TARGET_RATIO) if issue_set else None
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--json", action="store_true", help="the figures as JSON on stdout")
    p.add_argument(
        "--seeds", type=int, nargs="+", default=[0, 1, 2], help="plant and link seeds (default 0 1 2)"
    )
    p.add_argument("--duration", type=float, default=HELIX_S, help=f"mission seconds (default {HELIX_S:g})")
    p.add_argument("--gcs-arg", action="append", default=[], metavar="ARG",
                   help="one more argument for oat-gcs in every run, repeatable")  # fmt: skip
    p.add_argument(
        "--loss",
        type=float,
        default=IMPAIRED["loss"],
        help=f"impaired run: loss probability per frame or block (default {IMPAIRED['loss']:g})",
    )
    p.add_argument(
        "--loss-block",
        type=int,
        default=None,
        help=f"impaired run, --loss-unit block: lost block bytes (default {AIR_BLOCK_BYTES})",
    )
    p.add_argument(
        "--loss-unit",
        choices=LOSS_UNITS,
        default=IMPAIRED["loss_unit"],
        help="impaired run: what --loss loses, whole MAVLink frames (default: a SiK radio with MAVLink "
        "framing) or blocks of the byte stream (oat-hil up --loss-unit)",
    )
    p.add_argument(
        "--latency-ms",
        type=float,
        default=IMPAIRED["latency_s"] * 1e3,
        help=f"impaired run: one-way latency (default {IMPAIRED['latency_s'] * 1e3:g} ms)",
    )
    p.add_argument(
        "--ber",
        type=float,
        default=IMPAIRED["ber"],
        help=f"impaired run: bit error rate (default {IMPAIRED['ber']:g})",
    )
    p.add_argument(
        "--impair",
        choices=IMPAIRED_DIRECTIONS,
        default="both",
        help="impaired run: which way (oat-hil up --impair; default both, the issue's)",
    )
    args = p.parse_args()
    if args.loss_block is None:
        args.loss_block = AIR_BLOCK_BYTES if args.loss_unit == "block" else 1
    impaired: dict[str, Any] = {
        "loss": args.loss, "loss_unit": args.loss_unit, "latency_s": args.latency_ms / 1e3, "ber": args.ber
    }  # fmt: skip
    # The issue's set: its loss, latency and bit errors both ways; the loss as whole MAVLink frames
    # (the default), or as the harsher 64-byte stream blocks, reported with its unit.
    issue_set = args.impair == "both" and impaired == {**IMPAIRED, "loss_unit": args.loss_unit} and (
        args.loss_unit == "mavlink" or args.loss_block == AIR_BLOCK_BYTES
    )
    impaired["loss_block_bytes"] = args.loss_block
    impaired["impaired_direction"] = args.impair
    if args.loss == 0.0 and args.latency_ms == 0.0 and args.ber == 0.0:
        p.error("the impaired run has no impairment left (--loss, --latency-ms and --ber all 0)")
    try:  # the radio's own checks, before the first run
        UpConfig(log_dir=Path("."), **impaired).radio_impairments()
    except OatError as err:
        p.error(str(err))
    if not (math.isfinite(args.duration) and args.duration > 0.0):
        p.error(f"--duration must be > 0 s, got {args.duration}")
    servo = load_vehicle().servo
    slew_step = servo.slew_rate_rad_s / load_scenario("helix").control_rate_hz  # one control period's
    gcs_args = tuple(args.gcs_arg)
    result: dict[str, Any] = {
        "load_average_start": os.getloadavg(),
        "duration_s": args.duration,
        "impairments": impaired,
        "issue_impairments": issue_set,
        "gcs_args": list(gcs_args),
        "seeds": {},
    }
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="bench-link-helix-") as tmp:
        work = Path(tmp)
        for i, seed in enumerate(args.seeds):
            row: dict[str, Any] = {}
            for kind in ("clean", "impaired"):
                print(f"[{i + 1}/{len(args.seeds)}] seed {seed} {kind} ({time.monotonic() - t0:.0f} s)",
                      file=sys.stderr)  # fmt: skip
                r = _one(work, f"{kind}-{seed}", seed, args.duration, gcs_args,
                         impaired if kind == "impaired" else None)  # fmt: skip
                truth = Path(r.pop("truth_path"))
                # a run that ended before the plant wrote its truth (oat-gcs refused to start, say)
                # is kept with its error; the other seeds still run
                r["servo_gap_share"] = servo_gap_share(truth, servo, slew_step) if truth.exists() else None
                if r["error"] is None and not truth.exists():
                    r["error"] = f"no truth log ({truth.name})"
                row[kind] = r
            c, m = row["clean"]["rmse_total"], row["impaired"]["rmse_total"]
            row["ratio"] = m / c if c and m is not None else None
            result["seeds"][str(seed)] = row
    rows = list(result["seeds"].values())
    result.update(summarise(rows, issue_set))
    ok = result["runs_ok"]
    result["wall_s"] = time.monotonic() - t0
    result["load_average_end"] = os.getloadavg()
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        for seed, r in result["seeds"].items():
            print(f"seed {seed}: clean {r['clean']['rmse_total']}, impaired {r['impaired']['rmse_total']}, "
                  f"ratio {r['ratio']}")  # fmt: skip
        if ok:
            print(f"medians {result['median_rmse_clean']:.4f} / {result['median_rmse_impaired']:.4f} = "
                  f"{result['ratio_of_medians']:.2f}x (per seed {result['seed_ratio_min']:.2f}-"
                  f"{result['seed_ratio_max']:.2f}x; target {TARGET_RATIO:g}x)")  # fmt: skip
    return 0 if ok == len(rows) else 1


if __name__ == "__main__":
    sys.exit(main())

"""``oat-telemetry``: inspect a captured run (summary, CSV export, PNG plots).

``oat-telemetry summary RUN_DIR [--json]`` rebuilds ``summary.json`` from the
``.tlog`` and the run log and shows it; ``export RUN_DIR [--out DIR]`` writes one CSV
per run-log record kind plus ``packets.csv`` (every packet of the ``.tlog``);
``plot RUN_DIR [--out DIR]`` writes PNGs: tracking against reference per DOF,
errors, thruster forces and angles, PWM, Theta-tilde norm, link quality.
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from groundstation.control_types import DOF_NAMES
from groundstation.telemetry import (
    RUNLOG_NAME,
    SUMMARY_NAME,
    TLOG_NAME,
    RunLogContents,
    TlogContents,
    as_number,
    build_summary,
    field_names,
    flatten,
    gcs_system_id_of,
    group_by_kind,
    iter_messages,
    load_summary,
    read_runlog,
    read_tlog,
    tracking_errors,
    vector_series,
    write_summary,
)
from protocol.cli_support import add_verbose_argument, int_in, setup_logging
from protocol.errors import OatError

_log = logging.getLogger(__name__)

_UNITS = ("m", "m", "m", "deg", "deg", "deg")


def _load(run_dir: Path) -> tuple[RunLogContents, TlogContents]:
    if not run_dir.is_dir():
        raise FileNotFoundError(f"{run_dir}: not a run directory")
    runlog = (
        read_runlog(run_dir / RUNLOG_NAME)
        if (run_dir / RUNLOG_NAME).exists()
        else RunLogContents([], False, 0)
    )
    tlog = read_tlog(run_dir / TLOG_NAME) if (run_dir / TLOG_NAME).exists() else TlogContents([], 0)
    if not runlog.records and not tlog.records:
        raise FileNotFoundError(f"{run_dir}: neither {RUNLOG_NAME} nor {TLOG_NAME} holds a record")
    return runlog, tlog


# ---------------------------------------------------------------- summary


def _existing_summary(run_dir: Path) -> dict[str, Any]:
    """The run directory's summary.json, or {} when it is missing or unreadable (said so)."""
    if not (run_dir / SUMMARY_NAME).exists():
        return {}
    try:
        return load_summary(run_dir)
    except OatError as err:
        _log.warning("%s: rebuilt from the logs only", err)
        return {}


def cmd_summary(args: argparse.Namespace) -> int:
    """Rebuild, write and show the summary (what only the run knew, e.g. its exit code, is kept)."""
    run_dir = Path(args.run_dir)
    _load(run_dir)
    rebuilt = build_summary(run_dir, gcs_system_id=args.gcs_system_id)
    # oat-gcs's own summary.json also holds what no log file says (controller, mission, exit code and
    # reason, stale steps, ...): those keys stay, the ones rebuilt from the files are refreshed
    summary = {**_existing_summary(run_dir), **rebuilt}
    path = write_summary(run_dir, summary)
    if args.json:
        print(json.dumps(summary, indent=2, sort_keys=True))
        return 0
    print(f"run {run_dir}  (written {path.name})")
    d = summary["durations"]
    print(f"  duration: run {d.get('run_s', 0.0):.2f} s, tlog {d.get('tlog_s', 0.0):.2f} s")
    rmse = summary["rmse"]
    cells = [f"{k}={v:.4f}" for k, v in rmse.items() if v is not None]
    print(f"  rmse ({', '.join(summary['rmse_dofs'])}): {' '.join(cells) or 'n/a'}")
    st = summary["solve_time_us"]
    if st["n"]:
        print(f"  solve time: median {st['median']:.0f} us, p99 {st['p99']:.0f} us (n={st['n']})")
    print(f"  overruns: {summary['overruns']}")
    link = summary.get("link", {})
    if link:
        print(
            f"  link: rx {link['rx_packets']} pkts / {link['rx_bytes']} B, tx {link['tx_packets']} pkts / "
            f"{link['tx_bytes']} B, rx lost {link['rx_lost_by_seq']} ({100 * link['rx_loss_ratio']:.2f} %)"
        )
        for source, src in link.get("rx_by_source", {}).items():
            print(
                f"    from {source}: {src['packets']} pkts, lost {src['lost_by_seq']} "
                f"({100 * src['loss_ratio']:.2f} %)"
            )
    for direction in ("rx", "tx"):
        msgs = summary["messages"].get(direction, {})
        if msgs:
            print(f"  {direction}: " + ", ".join(f"{k} {v}" for k, v in msgs.items()))
    return 0


# ---------------------------------------------------------------- export


def _write_csv(path: Path, rows: Sequence[dict[str, Any]]) -> None:
    columns = field_names(rows)
    with path.open("w", newline="", encoding="utf-8") as fh:
        writer = csv.DictWriter(fh, fieldnames=columns, extrasaction="ignore")
        writer.writeheader()
        for row in rows:
            writer.writerow({k: ("" if v is None else v) for k, v in row.items()})


def cmd_export(args: argparse.Namespace) -> int:
    """One CSV per record kind, plus every packet of the ``.tlog``."""
    run_dir = Path(args.run_dir)
    runlog, tlog = _load(run_dir)
    out = Path(args.out) if args.out else run_dir / "csv"
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for kind, records in sorted(group_by_kind(runlog).items()):
        path = out / f"{kind}.csv"
        _write_csv(path, [flatten(r) for r in records])
        written.append(path)
    if tlog.records:
        gcs = args.gcs_system_id if args.gcs_system_id is not None else gcs_system_id_of(runlog)
        rows = [
            {
                "wall_s": f"{r.wall_s:.6f}",
                "direction": "tx" if r.info.sysid == gcs else "rx",
                "sysid": r.info.sysid,
                "compid": r.info.compid,
                "seq": r.info.seq,
                "msg_id": r.info.msg_id,
                "name": r.name,
                "length": r.info.length,
                "signed": int(r.info.signed),
            }
            for r in tlog.records
        ]
        path = out / "packets.csv"
        _write_csv(path, rows)
        written.append(path)
    for path in written:
        print(path)
    return 0


# ---------------------------------------------------------------- plots


def _is_number(x: Any) -> bool:
    return math.isfinite(as_number(x))


def _positive_number(x: Any) -> bool:
    return _is_number(x) and x > 0


def _vectors(
    records: Sequence[dict[str, Any]], key: str, width: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`vector_series` without the records whose time is not a number (said once, as a warning);
    entries that are not numbers stay as NaN gaps."""
    t, rows = vector_series(records, key, width)
    bad = ~np.isfinite(t)
    if bad.any():
        _log.warning("%d record(s) of %s with a time that is not a number left out of the plots",
                     int(bad.sum()), key)  # fmt: skip
    return t[~bad], rows[~bad]


def _scalar(records: Sequence[dict[str, Any]], key: str, t_key: str = "t_s") -> tuple[np.ndarray, np.ndarray]:
    """Times and values of a numeric field; records where either is not a number are left out."""
    pairs = [(r[t_key], r[key]) for r in records if _is_number(r.get(key)) and _is_number(r.get(t_key))]
    arr = np.array(pairs, dtype=np.float64).reshape(-1, 2)
    return arr[:, 0], arr[:, 1]


def _display(j: int, values: np.ndarray) -> np.ndarray:
    return np.degrees(values) if j >= 3 else values


def cmd_plot(args: argparse.Namespace) -> int:
    """Write the PNGs that the data allows; say which were skipped and why."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    run_dir = Path(args.run_dir)
    runlog, tlog = _load(run_dir)
    out = Path(args.out) if args.out else run_dir / "plots"
    out.mkdir(parents=True, exist_ok=True)
    groups = group_by_kind(runlog)
    written: list[Path] = []
    skipped: list[str] = []

    def save(fig: Any, name: str) -> None:
        path = out / name
        fig.tight_layout()
        fig.savefig(path, dpi=args.dpi)
        plt.close(fig)
        written.append(path)

    refs, ests = groups.get("reference", []), groups.get("estimate", [])
    if refs or ests:
        fig, axes = plt.subplots(3, 2, figsize=(11, 8), sharex=True)
        t_r, eta_r = _vectors(refs, "eta", len(DOF_NAMES))
        t_e, eta_e = _vectors(ests, "eta", len(DOF_NAMES))
        for j, ax in enumerate(axes.T.reshape(-1)):
            if eta_e.size:
                ax.plot(t_e, _display(j, eta_e[:, j]), label="estimate", lw=1.2)
            if eta_r.size:
                ax.plot(t_r, _display(j, eta_r[:, j]), "--", label="reference", lw=1.0)
            ax.set_ylabel(f"{DOF_NAMES[j]} ({_UNITS[j]})")
            ax.grid(True, alpha=0.3)
        axes[0, 0].legend(loc="best")
        for ax in axes[-1]:
            ax.set_xlabel("t (s)")
        fig.suptitle("Tracking against reference")
        save(fig, "tracking.png")
    else:
        skipped.append("tracking.png: no reference or estimate records")

    t_err, err, dofs = tracking_errors(runlog)
    if err.size:
        fig, axes = plt.subplots(len(dofs), 1, figsize=(9, 1.6 * len(dofs) + 1), sharex=True, squeeze=False)
        for ax, j in zip(axes[:, 0], dofs, strict=True):
            ax.plot(t_err, _display(j, err[:, j]), lw=1.0)
            ax.set_ylabel(f"e_{DOF_NAMES[j]} ({_UNITS[j]})")
            ax.grid(True, alpha=0.3)
        axes[-1, 0].set_xlabel("t (s)")
        fig.suptitle("Tracking errors (estimate - reference)")
        save(fig, "errors.png")
    else:
        skipped.append("errors.png: needs both reference and estimate records")

    alloc = groups.get("allocation", [])
    if alloc:
        t_f, force = _vectors(alloc, "force_n")
        t_a, angle = _vectors(alloc, "angle_rad")
        fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
        for i in range(force.shape[1]):
            ax1.plot(t_f, force[:, i], label=f"f{i + 1}", lw=1.0)
        for i in range(angle.shape[1]):
            ax2.plot(t_a, np.degrees(angle[:, i]), label=f"th{i + 1}", lw=1.0)
        ax1.set_ylabel("force (N)")
        ax2.set_ylabel("angle (deg)")
        ax2.set_xlabel("t (s)")
        for ax in (ax1, ax2):
            ax.grid(True, alpha=0.3)
            ax.legend(loc="upper right", ncol=4, fontsize="small")
        fig.suptitle("Thruster forces and angles")
        save(fig, "forces_angles.png")
    else:
        skipped.append("forces_angles.png: no allocation records")

    servo = [(t, m) for t, m in iter_messages(tlog) if m.get_type() == "SERVO_OUTPUT_RAW"]
    if servo:
        t0 = servo[0][0]
        t = np.array([s[0] - t0 for s in servo])
        fig, ax = plt.subplots(figsize=(9, 4.5))
        for ch in range(1, 9):
            values = np.array([getattr(m, f"servo{ch}_raw") for _, m in servo], dtype=np.float64)
            if np.any(values):
                ax.plot(t, values, label=f"ch{ch}", lw=1.0)
        ax.set_ylabel("PWM (us)")
        ax.set_xlabel("t since first SERVO_OUTPUT_RAW (s)")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper right", ncol=4, fontsize="small")
        fig.suptitle("PWM output by the board (SERVO_OUTPUT_RAW)")
        save(fig, "pwm.png")
    else:
        skipped.append("pwm.png: no SERVO_OUTPUT_RAW in the tlog")

    control = groups.get("control", [])
    t_th, theta = _scalar(control, "theta_tilde_norm")
    t_xt, x_tilde = _scalar(control, "adapt_x_tilde_norm")
    if theta.size:
        fig, ax = plt.subplots(figsize=(9, 3.5))
        ax.plot(t_th, theta, lw=1.0)
        ax.set_ylabel("||Theta-tilde||")
        ax.set_xlabel("t (s)")
        ax.grid(True, alpha=0.3)
        fig.suptitle("Adaptive model estimation error (against the true model)")
        save(fig, "theta_tilde.png")
    elif x_tilde.size:
        # online (oat-gcs) the true model is unknown: the adaptive law's own prediction error instead
        fig, ax = plt.subplots(figsize=(9, 3.5))
        ax.plot(t_xt, x_tilde, lw=1.0)
        ax.set_ylabel("||x-tilde||")
        ax.set_xlabel("t (s)")
        ax.grid(True, alpha=0.3)
        fig.suptitle("Adaptive model prediction error (Theta-tilde needs the true model: offline runs only)")
        save(fig, "adaptation.png")
        skipped.append("theta_tilde.png: no theta_tilde_norm (online run); adaptation.png written instead")
    else:
        skipped.append("theta_tilde.png: no control record with theta_tilde_norm or adapt_x_tilde_norm")

    if tlog.records:
        wall = np.array([r.wall_s for r in tlog.records])
        t0 = wall[0]
        gcs = args.gcs_system_id if args.gcs_system_id is not None else gcs_system_id_of(runlog)
        tx = np.array([r.info.sysid == gcs for r in tlog.records])
        size = np.array([len(r.raw) for r in tlog.records], dtype=np.float64)
        # 1 s bins; a run shorter than 10 s of wall time gets ten bins (a single bin draws nothing)
        span = max(float(wall[-1] - t0), 1e-3)
        width = 1.0 if span >= 10.0 else span / 10.0
        edges = width * np.arange(math.ceil(span / width) + 1)  # (histogram's last bin holds its edge)
        opened = next((r for r in groups.get("event", []) if r.get("name") == "board_link"), {})
        baud = opened.get("serial_baud")  # None: a network link, or a run log before 2026-12-24
        baud = baud if _positive_number(baud) else None
        fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(9, 5.5), sharex=True)
        for mask, label in ((~tx, "rx (board -> GCS)"), (tx, "tx (GCS -> board)")):
            counts, _ = np.histogram(wall[mask] - t0, edges)
            nbytes, _ = np.histogram(wall[mask] - t0, edges, weights=size[mask])
            ax1.stairs(counts / width, edges, label=label)
            load = nbytes / width * 10 / baud * 100 if baud else nbytes / width
            ax2.stairs(load, edges, label=label)
        ax1.set_ylabel("packets / s")
        ax2.set_ylabel(f"% of {baud:g} baud (8N1)" if baud else "bytes / s")
        ax2.set_xlabel("t since first packet (s)")
        for ax in (ax1, ax2):
            ax.grid(True, alpha=0.3)
            ax.legend(loc="upper right", fontsize="small")
        link = groups.get("link", [])
        if link:
            w_l, lost = _scalar(link, "lost", "wall_s")
            if w_l.size:
                ax3 = ax1.twinx()
                ax3.plot(w_l - t0, lost, "r:", label="lost (cumulative, reported)")
                ax3.set_ylabel("lost packets")
        fig.suptitle("Link quality")
        save(fig, "link.png")
    else:
        skipped.append("link.png: empty tlog")

    for path in written:
        print(path)
    for reason in skipped:
        print(f"skipped {reason}", file=sys.stderr)
    return 0 if written else 1


# ---------------------------------------------------------------- entry point


def build_parser() -> argparse.ArgumentParser:
    """The ``oat-telemetry`` parser."""
    parser = argparse.ArgumentParser(prog="oat-telemetry", description=__doc__.splitlines()[0])
    add_verbose_argument(parser)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def common(p: argparse.ArgumentParser) -> None:
        p.add_argument("run_dir", metavar="RUN_DIR", help="directory holding telemetry.tlog and run.jsonl")
        p.add_argument(
            "--gcs-system-id",
            type=int_in(1, 255),  # MAVLink system ids
            default=None,
            help="system id of the GCS in the tlog (default: from the run log, else 255)",
        )

    p = sub.add_parser("summary", help="rebuild and show summary.json")
    common(p)
    p.add_argument("--json", action="store_true", help="print the summary as JSON on stdout")
    p.set_defaults(_run=cmd_summary)
    p = sub.add_parser("export", help="CSV per record kind and per packet")
    common(p)
    p.add_argument("--out", help="output directory (default RUN_DIR/csv)")
    p.set_defaults(_run=cmd_export)
    p = sub.add_parser("plot", help="PNG plots of tracking, errors, forces/angles, PWM, Theta-tilde, link")
    common(p)
    p.add_argument("--out", help="output directory (default RUN_DIR/plots)")
    p.add_argument("--dpi", type=int_in(10, 1200), default=110, help="resolution of the PNGs (default 110)")
    p.set_defaults(_run=cmd_plot)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``oat-telemetry``."""
    parser = build_parser()
    args = parser.parse_args(argv)
    setup_logging(args.verbose)
    try:
        return int(args._run(args))
    except (OatError, OSError) as err:  # OSError: an output directory that cannot be made or written
        print(f"oat-telemetry {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

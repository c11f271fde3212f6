"""``oat-hil regions``: the attainable force/moment regions of the paper's Fig. 5 and Table II."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from hil.cli_types import finite_float, output_dir

HELP = "attainable force/moment regions (paper Fig. 5), their circularity next to Table II"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``oat-hil regions``."""
    parser.add_argument(
        "--vehicle", type=Path, default=None, help="vehicle description TOML (default: the OAT-AUV)"
    )
    parser.add_argument("--json", action="store_true", help="machine-readable output on stdout")
    parser.add_argument(
        "--plot", type=output_dir, default=None, metavar="DIR", help="write Fig. 5-like PNGs into DIR"
    )
    parser.add_argument(
        "--aurora-tilt-deg",
        type=finite_float(0.0, 90.0),
        default=45.0,
        help="inclination of the fixed-tilt (AURORA-like) comparison thrusters, 0..90 (default 45)",
    )


def _out(text: str) -> None:
    # CLI output; sys.stdout directly because ruff's T20 exemption covers only cli.py
    sys.stdout.write(text + "\n")


def _figures(region: Any) -> dict[str, float]:
    return {
        "circularity": region.circularity,
        "area": region.area,
        "perimeter": region.perimeter,
        "rel_error": region.rel_error,
    }


def _plot(out_dir: Path, oat: dict[str, Any], aurora: dict[str, Any], paper: dict[str, float]) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    letters = "abcdef"
    written = []
    fig_all, axes = plt.subplots(2, 3, figsize=(12, 8))
    for idx, (name, reg) in enumerate(oat.items()):
        unit = "N" if name.startswith("F") else "N m"
        x_label, y_label = name.split("-")
        single, ax1 = plt.subplots(figsize=(4.5, 4.5))
        for ax in (axes.flat[idx], ax1):
            a = aurora[name].boundary
            o = reg.boundary
            ax.fill(
                a[:, 0],
                a[:, 1],
                color="tab:blue",
                alpha=0.35,
                label=f"AURORA-like ({aurora[name].circularity:.3f})",
            )
            ax.plot(a[:, 0], a[:, 1], color="tab:blue", lw=1.0)
            ax.fill(o[:, 0], o[:, 1], color="tab:red", alpha=0.35, label=f"OAT-AUV ({reg.circularity:.3f})")
            ax.plot(o[:, 0], o[:, 1], color="tab:red", lw=1.0)
            ax.set_aspect("equal", adjustable="datalim")
            ax.set_xlabel(f"{x_label} / {unit}")
            ax.set_ylabel(f"{y_label} / {unit}")
            ax.set_title(f"({letters[idx]}) {name}   paper: {paper[name]:.2f}")
            ax.grid(True, lw=0.3)
            ax.legend(fontsize=7, loc="upper right")
        single.tight_layout()
        path = out_dir / f"fig5{letters[idx]}_{name.replace('-', '_')}.png"
        single.savefig(path, dpi=120)
        plt.close(single)
        written.append(path)
    fig_all.suptitle("Attainable force and moment regions (red OAT-AUV, blue fixed-tilt AURORA-like)")
    fig_all.tight_layout()
    path = out_dir / "fig5_regions.png"
    fig_all.savefig(path, dpi=120)
    plt.close(fig_all)
    written.append(path)
    return written


def run(args: argparse.Namespace) -> int:
    """Compute, print and optionally plot the regions."""
    from hil.regions import (
        PAPER_TABLE_II,
        aurora_like_configuration,
        disc_generators,
        fixed_generators,
        regions,
    )
    from protocol.vehicle import load_vehicle

    vehicle = load_vehicle(args.vehicle)
    oat = regions(disc_generators(vehicle))
    config = aurora_like_configuration(vehicle, math.radians(args.aurora_tilt_deg))
    aurora = regions(fixed_generators(config, vehicle.force_max_n))
    paper = dict(PAPER_TABLE_II)
    written = _plot(args.plot, oat, aurora, paper) if args.plot is not None else []
    if args.json:
        doc = {
            "vehicle": vehicle.name,
            "planes": {name: _figures(r) for name, r in oat.items()},
            "paper": paper,
            "aurora_like": {
                "tilt_deg": args.aurora_tilt_deg,
                "thrusters": [
                    {"position_m": t.position_m.round(6).tolist(), "direction": t.direction.round(6).tolist()}
                    for t in config
                ],
                "planes": {name: _figures(r) for name, r in aurora.items()},
            },
            "units": {
                "force_planes": "area N^2, perimeter N",
                "moment_planes": "area (N m)^2, perimeter N m",
            },
            "plots": [str(p) for p in written],
        }
        json.dump(doc, sys.stdout, indent=2)
        sys.stdout.write("\n")
        return 0
    _out(f"Attainable regions of {vehicle.name} (exact, from the geometry) beside the paper's Table II")
    _out(f"{'plane':8s} {'ours':>7s} {'paper':>6s} {'area':>10s} {'perimeter':>10s}   {'AURORA-like':>11s}")
    for name, r in oat.items():
        _out(
            f"{name:8s} {r.circularity:7.4f} {paper[name]:6.2f} {r.area:10.4f} {r.perimeter:10.4f}"
            f"   {aurora[name].circularity:11.4f}"
        )
    for p in written:
        _out(f"wrote {p}")
    return 0

"""Attainable regions: exactness against closed forms and sampled hulls, shapes, the CLI."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.spatial import ConvexHull

from hil.cli import main
from hil.regions import (
    PAPER_TABLE_II,
    PLANES,
    aurora_like_configuration,
    disc_generators,
    fixed_generators,
    planar_region,
    regions,
)
from protocol.vehicle import load_vehicle

VEHICLE = load_vehicle()
F = VEHICLE.force_max_n
D_M = 2.0 * abs(VEHICLE.thrusters[0].position_m[1])
L_M = 2.0 * abs(VEHICLE.thrusters[2].position_m[0])
OAT = regions(disc_generators(VEHICLE))
AURORA = regions(fixed_generators(aurora_like_configuration(VEHICLE), F))


def stadium(radius: float, straight: float) -> tuple[float, float]:
    """(area, perimeter) of a disc of ``radius`` swept along a segment of length ``straight``."""
    return math.pi * radius**2 + 2 * radius * straight, 2 * math.pi * radius + 2 * straight


def test_fx_fy_is_the_square_of_fig5a() -> None:
    r = OAT["Fx-Fy"]
    assert round(r.circularity, 3) == round(math.pi / 4, 3)
    assert r.circularity == pytest.approx(math.pi / 4, abs=1e-12)
    side = 4 * F  # X = a1 + a2, Y = a3 + a4, each in [-2F, 2F]
    assert r.area == pytest.approx(side**2, rel=1e-12)
    assert r.perimeter == pytest.approx(4 * side, rel=1e-12)


@pytest.mark.parametrize(
    ("plane", "expected"),
    [
        ("Fy-Fz", stadium(2 * F, 4 * F)),  # thrusters 3, 4: discs in (Y, Z); 1, 2: Z segments
        ("Fx-Fz", stadium(2 * F, 4 * F)),
        (
            "Mx-My",
            ((2 * D_M * F) * (2 * L_M * F), 2 * (2 * D_M * F + 2 * L_M * F)),
        ),  # K from 1, 2; M from 3, 4
        ("My-Mz", stadium(L_M * F, 2 * D_M * F)),  # 3, 4: discs radius l/2 F in (M, N); 1, 2: N segments
        ("Mx-Mz", stadium(D_M * F, 2 * L_M * F)),
    ],
)
def test_closed_forms(plane: str, expected: tuple[float, float]) -> None:
    r = OAT[plane]
    assert r.area == pytest.approx(expected[0], rel=1e-10)
    assert r.perimeter == pytest.approx(expected[1], rel=1e-10)
    assert r.rel_error < 1e-9


def _sampled_hull(
    generators: list[np.ndarray], plane: tuple[int, int], n_dir: int = 2000, n_disc: int = 2000
) -> tuple[float, float]:
    """Inner polygon by brute force: per direction, each generator's best sampled disc point."""
    ang = np.linspace(0, 2 * np.pi, n_disc, endpoint=False)
    disc = np.stack([np.cos(ang), np.sin(ang)])  # unit-circle samples (the boundary suffices)
    dirs = np.linspace(0, 2 * np.pi, n_dir, endpoint=False)
    u = np.stack([np.cos(dirs), np.sin(dirs)])
    pts = np.zeros((2, n_dir))
    for g in generators:
        m = g[list(plane), :]
        img = m @ disc  # (2, n_disc)
        best = np.argmax(u.T @ img, axis=1)
        pts += img[:, best]
    hull = ConvexHull(pts.T)
    return hull.volume, hull.area  # 2-D: volume is the area, area the perimeter


@pytest.mark.parametrize("plane", list(PLANES))
@pytest.mark.parametrize("config", ["oat", "aurora"])
def test_exact_agrees_with_sampled_hull(plane: str, config: str) -> None:
    gens = (
        disc_generators(VEHICLE)
        if config == "oat"
        else fixed_generators(aurora_like_configuration(VEHICLE), F)
    )
    exact = planar_region(gens, plane)
    area, per = _sampled_hull(gens, PLANES[plane])
    assert area <= exact.area * (1 + 1e-12)  # an inscribed polygon never exceeds the exact region
    assert area == pytest.approx(exact.area, rel=2e-4)
    assert per == pytest.approx(exact.perimeter, rel=2e-4)


def _face_extent(boundary: np.ndarray, axis: int) -> float:
    """Extent, along the other axis, of the face where ``axis`` is at its maximum."""
    top = boundary[:, axis].max()
    face = boundary[boundary[:, axis] >= top - 1e-6 * abs(top)]
    return float(np.ptp(face[:, 1 - axis]))


@pytest.mark.parametrize("plane", ["Fx-Fy", "Mx-My"])
def test_square_versus_diamond(plane: str) -> None:
    """OAT: the other component keeps its full range at one's maximum; AURORA-like: it must be 0."""
    oat, aur = OAT[plane].boundary, AURORA[plane].boundary
    for axis in (0, 1):
        assert _face_extent(oat, axis) == pytest.approx(np.ptp(oat[:, 1 - axis]), rel=1e-6)
        assert _face_extent(aur, axis) < 1e-5 * np.ptp(aur[:, 1 - axis])
        top = aur[np.argmax(aur[:, axis])]
        assert abs(top[1 - axis]) < 1e-6 * np.ptp(aur[:, 1 - axis])  # the vertex sits on the axis


def test_cli_json_reports_all_planes_beside_paper(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["regions", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert set(doc["planes"]) == set(PLANES) == set(doc["paper"])
    assert round(doc["planes"]["Fx-Fy"]["circularity"], 3) == 0.785
    for name, fig in doc["planes"].items():
        assert fig["circularity"] == pytest.approx(4 * math.pi * fig["area"] / fig["perimeter"] ** 2)
        assert doc["paper"][name] == PAPER_TABLE_II[name]
        assert 0.0 < fig["circularity"] <= 1.0
    assert set(doc["aurora_like"]["planes"]) == set(PLANES)
    assert len(doc["aurora_like"]["thrusters"]) == 4


@pytest.mark.slow
def test_cli_plot_writes_pngs(tmp_path: pytest.TempPathFactory, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["regions", "--plot", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    pngs = sorted(tmp_path.glob("*.png"))  # type: ignore[attr-defined]
    assert len(pngs) == 7
    for p in pngs:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert p.stat().st_size > 5000
    assert "Fx-Fy" in out and "0.7854" in out

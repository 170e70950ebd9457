"""Tests for the level-ice sheet tessellator (dpdem_warp.sheet): geometry, adjacency, inputs."""
import math

import numpy as np
import pytest

from dpdem_warp.sheet import (
    DRAFT_FRACTION,
    SheetError,
    SheetTessellation,
    hex_sheet,
    square_sheet,
    validate,
    voronoi_sheet,
)

SQRT3 = math.sqrt(3.0)


def area(poly):
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def brute_force_adjacency(cells, tol):
    """Pairs of cells with collinear, oppositely running edges that overlap over more than tol.

    Independent of the library: pure geometry on the coordinate arrays, O(N²) with a bbox filter.
    Returns {(i, j): (overlap start, overlap end)}.
    """
    lo = np.array([c.min(axis=0) for c in cells]) - tol
    hi = np.array([c.max(axis=0) for c in cells]) + tol
    found = {}
    for i in range(len(cells)):
        for j in range(i + 1, len(cells)):
            if (lo[i] > hi[j]).any() or (lo[j] > hi[i]).any():
                continue
            for a0, a1 in zip(cells[i], np.roll(cells[i], -1, axis=0)):
                t = (a1 - a0) / np.linalg.norm(a1 - a0)
                nrm = np.array([-t[1], t[0]])
                for b0, b1 in zip(cells[j], np.roll(cells[j], -1, axis=0)):
                    if abs((b0 - a0) @ nrm) > tol or abs((b1 - a0) @ nrm) > tol:
                        continue
                    s0, s1 = sorted([(b0 - a0) @ t, (b1 - a0) @ t])
                    start, end = max(0.0, s0), min(float((a1 - a0) @ t), s1)
                    if end - start > tol:
                        found[(i, j)] = (a0 + start * t, a0 + end * t)
    return found


def assert_adjacency_matches_geometry(tess, tol):
    found = brute_force_adjacency(tess.cells, tol)
    listed = {tuple(map(int, e)): seg for e, seg in zip(tess.shared_edges, tess.shared_segments)}
    assert set(found) == set(listed)
    for pair, (p, q) in found.items():
        seg = listed[pair]
        # the library's segment and the independently found overlap are the same points
        assert min(np.abs(seg - [p, q]).max(), np.abs(seg - [q, p]).max()) < tol


def eq_diameter_and_width(tess):
    """Per cell: equivalent diameter sqrt(4A/π) and 4A/perimeter [m]."""
    a = np.array([area(c) for c in tess.cells])
    per = np.array([np.linalg.norm(np.roll(c, -1, axis=0) - c, axis=1).sum() for c in tess.cells])
    return np.sqrt(4 * a / math.pi), 4 * a / per


# ----------------------------------------------------------------------------- square


def test_square_counts_areas_and_adjacency():
    nx, ny, s = 7, 4, 0.5
    t = square_sheet(nx * s, ny * s, 0.8, s, origin=(10.0, -3.0))
    validate(t)
    assert len(t.cells) == nx * ny
    # 0.5 m, 3.5 m, 2 m are exact binary fractions: areas are exactly s² (any error is a bug)
    assert all(area(c) == s * s for c in t.cells)
    assert len(t.shared_edges) == nx * (ny - 1) + ny * (nx - 1)
    # diagonal cells touch at a point only; the brute force requires overlap > 1e-9 m, so the
    # counts agree only if point contacts are excluded
    assert_adjacency_matches_geometry(t, 1e-9)
    assert t.kind == "square" and t.seed is None
    # default draft: floating at rho_ice/rho_water of the thickness; exact arithmetic expected
    assert t.z_bottom == -DRAFT_FRACTION * 0.8 and t.thickness == 0.8
    assert abs(DRAFT_FRACTION - 0.8946) < 1e-4


def test_square_non_dividing_size_is_stretched_and_tiles():
    t = square_sheet(3.3, 2.0, 1.0, 1.0, z_bottom=-0.25)
    validate(t)
    assert len(t.cells) == 3 * 2 and t.z_bottom == -0.25
    # cells are 1.1 × 1.0: relative error 1e-12 is far below any wrong size (≥ 1e-2)
    assert all(abs(area(c) - 1.1) < 1e-12 for c in t.cells)


def test_tessellation_is_read_only_and_reports():
    t = square_sheet(2.0, 1.0, 0.5, 0.5)
    with pytest.raises(ValueError):
        t.cells[0][0, 0] = 5.0
    r = t.report()
    assert r["cells"] == 8 and r["area_mean"] == 0.25 and r["area_std"] == 0.0
    assert r["min_interior_angle_deg"] == pytest.approx(90.0, abs=1e-9)
    assert r["shortest_edge"] == 0.5 and r["removed_cells"] == 0
    assert "8 cells" in t.summary()


# ----------------------------------------------------------------------------- hex


def hex_counts(n, m):
    even, odd = m // 2 + 1, (m + 1) // 2  # rows 0..m
    cells = even * (n + 1) + odd * n
    edges = even * n + odd * (n - 1) + 2 * n * m
    return cells, edges


@pytest.mark.parametrize("n,m", [(1, 2), (5, 4), (6, 7)])
def test_hex_counts_areas_and_adjacency(n, m):
    s = 0.7
    t = hex_sheet(n * s, m * s * SQRT3 / 2, 0.5, s, origin=(-2.0, 5.0))
    validate(t)
    cells, edges = hex_counts(n, m)
    assert len(t.cells) == cells and len(t.shared_edges) == edges
    full = SQRT3 / 2 * s * s
    areas = np.array([area(c) for c in t.cells])
    # every cell is a whole, half or quarter regular hexagon; 1e-12 relative is rounding only
    ratio = areas / full
    assert np.allclose(ratio, np.round(ratio * 4) / 4, rtol=0, atol=1e-12)
    assert set(np.round(ratio * 4).astype(int)) <= {1, 2, 4}
    whole = [c for c, r in zip(t.cells, ratio) if abs(r - 1) < 1e-9]
    # interior rows 1..m-1 are unclipped in y; even rows lose their first and last cell to halves
    interior = range(1, m)
    assert len(whole) == sum(n if k % 2 else n - 1 for k in interior)
    # quarter hexagons sit at corners cut by both an x and a y boundary: rows 0 and m if even
    assert np.sum(np.abs(ratio - 0.25) < 1e-9) == 2 + (2 if m % 2 == 0 else 0)
    for c in whole:  # regular: all six edges have the circumradius s/√3 as length
        assert np.allclose(np.linalg.norm(np.roll(c, -1, axis=0) - c, axis=1), s / SQRT3,
                           rtol=1e-12)
    assert_adjacency_matches_geometry(t, 1e-9)


def test_hex_non_dividing_size_tiles_without_slivers():
    t = hex_sheet(10.3, 4.1, 0.5, 1.0)
    validate(t)
    full = max(area(c) for c in t.cells)
    # stretched lattice: smallest cell is still a quarter hexagon (to rounding), no slivers
    assert min(area(c) for c in t.cells) == pytest.approx(full / 4, rel=1e-12)


# ----------------------------------------------------------------------------- voronoi


@pytest.fixture(scope="module")
def vor():
    # far from the world origin so that coordinate rounding (1e-13 m here) is exercised
    return voronoi_sheet(30.0, 20.0, 0.6, 1.0, seed=7, origin=(500.0, -200.0))


def test_voronoi_tiles_the_rectangle(vor):
    validate(vor)  # convex + CCW, area to 1e-9 relative, every interior edge shared by exactly 2
    areas = np.array([area(c) for c in vor.cells])
    # 1e-12 relative: summation rounding of ~600 cells is ~1e-14; a missing corner sliver of a
    # 1e-3 m edge would be ≥ 1e-9 of the 600 m² sheet
    assert abs(areas.sum() - 600.0) < 1e-12 * 600.0
    for c in vor.cells:  # strictly convex, CCW: every turn is a left turn (cross > 0)
        e = np.roll(c, -1, axis=0) - c
        assert (e[:, 0] * np.roll(e[:, 1], -1) - e[:, 1] * np.roll(e[:, 0], -1) > 0).all()
    assert vor.kind == "voronoi" and vor.seed == 7
    # clipped exactly: vertices within 1e-6 m of a side lie on it to the last bit (a clip that
    # lands 1e-9 m off, e.g. a wrong mirror, would pass the area check but not this one)
    v = np.concatenate(vor.cells)
    for coord, side in [(0, 500.0), (0, 530.0), (1, -200.0), (1, -180.0)]:
        near = np.abs(v[:, coord] - side) < 1e-6
        assert near.sum() > 20 and (v[near, coord] == side).all()


def test_voronoi_shared_segments_are_exact_edges_of_both_cells(vor):
    for (i, j), (p, q) in zip(vor.shared_edges, vor.shared_segments):
        ci, cj = vor.cells[i], vor.cells[j]
        # the segment runs CCW about cell i and CW about cell j; the vertices are bit-identical
        # (stronger than the 1e-9 required) because neighbours share mesh vertices
        k = np.flatnonzero((ci == p).all(axis=1))
        assert len(k) == 1 and (ci[(k[0] + 1) % len(ci)] == q).all()
        k = np.flatnonzero((cj == q).all(axis=1))
        assert len(k) == 1 and (cj[(k[0] + 1) % len(cj)] == p).all()
    assert (vor.shared_edges[:, 0] < vor.shared_edges[:, 1]).all()


def test_voronoi_adjacency_matches_brute_force():
    t = voronoi_sheet(8.0, 6.0, 0.5, 1.0, seed=3)
    # 1e-9 m: shared vertices are identical, so overlaps are exact; the shortest kept edge is
    # ≥ 1e-3 m, so no real neighbour is missed and point contacts (length 0) are excluded
    assert_adjacency_matches_geometry(t, 1e-9)


def test_voronoi_reproducible_and_seed_dependent(vor):
    again = voronoi_sheet(30.0, 20.0, 0.6, 1.0, seed=7, origin=(500.0, -200.0))
    assert len(again.cells) == len(vor.cells)
    assert all(np.array_equal(a, b) for a, b in zip(again.cells, vor.cells))  # bit-identical
    assert np.array_equal(again.shared_edges, vor.shared_edges)
    assert np.array_equal(again.shared_segments, vor.shared_segments)
    other = voronoi_sheet(30.0, 20.0, 0.6, 1.0, seed=8, origin=(500.0, -200.0))
    same_shape = len(other.cells) == len(vor.cells)
    assert not same_shape or not all(np.array_equal(a, b) for a, b in zip(other.cells, vor.cells))


def test_voronoi_mean_cell_size(vor):
    r = vor.report()
    # seeds have density 1/cell_size² on a lattice fitted to the 30 × 20 m box: row/column
    # rounding changes the count by at most 0.5/columns ≈ 1.7 %, i.e. the size by < 0.9 %;
    # 1.5 % catches a wrong density (a √3/2 lattice-factor mistake is 7 %)
    assert math.sqrt(r["area_mean"]) == pytest.approx(1.0, rel=0.015)
    # well shaped after Lloyd: areas within ±40 % of the mean and no angle below 30°
    assert r["area_min"] > 0.6 * r["area_mean"] and r["area_max"] < 1.4 * r["area_mean"]
    assert r["min_interior_angle_deg"] > 30.0


def test_voronoi_small_cells_are_absorbed():
    # no Lloyd relaxation and a strict limit, so some cells are too small and must be absorbed
    t = voronoi_sheet(20.0, 15.0, 0.5, 1.0, seed=2, lloyd_iterations=0, min_cell_size=0.85)
    validate(t)
    assert t.removed_cells > 0 and t.report()["removed_cells"] == t.removed_cells
    d_eq, w = eq_diameter_and_width(t)
    # the limit is a hard floor on 4A/P (hence on the equivalent diameter, which is ≥ 4A/P);
    # short-edge collapses move vertices by < 1e-3 m, so allow 1e-3 relative
    assert d_eq.min() >= 0.85 * (1 - 1e-3) and w.min() >= 0.85 * (1 - 1e-3)


def test_voronoi_short_edges_are_collapsed():
    # unrelaxed seeds have near-cocircular quadruples; a 0.03 m limit forces collapses
    t = voronoi_sheet(20.0, 15.0, 0.5, 1.0, seed=5, lloyd_iterations=0, min_edge_length=0.03)
    validate(t)
    assert t.collapsed_edges > 0
    # every remaining edge (shared or on the boundary) is at least the limit
    assert t.report()["shortest_edge"] >= 0.03


def test_voronoi_convex_polygon_boundary():
    ang = np.linspace(0.0, 2 * math.pi, 8, endpoint=False)
    poly = np.stack([100 + 9 * np.cos(ang), 50 + 6 * np.sin(ang)], axis=1)[::-1]  # clockwise
    t = voronoi_sheet(None, None, 0.4, 0.8, seed=1, boundary=poly)
    validate(t)  # area of the heptagon to 1e-9, all cells inside, shared edges consistent
    assert area(t.boundary) > 0  # stored counter-clockwise
    # lattice points inside a polygon: count ≈ A/s² ± O(perimeter/s) ≈ ±4 % of 250 cells here
    assert math.sqrt(t.report()["area_mean"]) == pytest.approx(0.8, rel=0.04)
    tri = np.array([[0.0, 0.0], [12.0, 0.0], [3.0, 5.0]])  # acute 22.6° corner
    validate(voronoi_sheet(None, None, 0.4, 1.0, seed=4, boundary=tri))


# ----------------------------------------------------------------------------- bad input


@pytest.mark.parametrize("field,kwargs", [
    ("length", dict(length=0.0)),
    ("width", dict(width=-1.0)),
    ("thickness", dict(thickness=0.0)),
    ("cell_size", dict(cell_size=-0.5)),
    ("cell_size", dict(cell_size=float("nan"))),
    ("cell_size", dict(cell_size=4.5)),  # larger than the 4 m width
    ("origin", dict(origin=(0.0,))),
    ("draft_fraction", dict(draft_fraction=1.5)),
])
@pytest.mark.parametrize("build", [square_sheet, hex_sheet, voronoi_sheet])
def test_bad_sizes_name_the_field(build, field, kwargs):
    args = dict(length=10.0, width=4.0, thickness=0.5, cell_size=1.0) | kwargs
    if build is voronoi_sheet:
        args["seed"] = 0
    with pytest.raises(SheetError, match=field):
        build(**args)


@pytest.mark.parametrize("field,kwargs", [
    ("seed", dict(seed=-1)),
    ("seed", dict(seed=1.5)),
    ("min_cell_size", dict(min_cell_size=1.0)),
    ("min_edge_length", dict(min_edge_length=0.5)),
    ("lloyd_iterations", dict(lloyd_iterations=-1)),
    ("length and width", dict(boundary=[[0, 0], [1, 0], [0, 1]])),
])
def test_bad_voronoi_options_name_the_field(field, kwargs):
    args = dict(length=10.0, width=4.0, thickness=0.5, cell_size=1.0, seed=0) | kwargs
    with pytest.raises(SheetError, match=field):
        voronoi_sheet(**args)


@pytest.mark.parametrize("poly", [
    [[0, 0], [10, 0], [10, 10], [5, 3], [0, 10]],                 # reflex vertex
    [[0, 0], [5, 0], [10, 0], [10, 10], [0, 10]],                 # straight angle
    [[np.cos(a), np.sin(a)] for a in np.arange(5) * 4 * np.pi / 5],  # pentagram: turns twice
    [[0, 0], [10, 0], [10, 0], [0, 10]],                          # repeated vertex
    [[0, 0], [10, 0]],                                            # too few vertices
])
def test_bad_boundary_is_rejected(poly):
    with pytest.raises(SheetError, match="boundary"):
        voronoi_sheet(None, None, 0.5, 0.1, seed=0, boundary=np.array(poly, float) * 10)


# ----------------------------------------------------------------------------- validate itself


def corrupt(tess, **changes):
    fields = {k: getattr(tess, k) for k in SheetTessellation.__dataclass_fields__}
    return SheetTessellation(**(fields | changes))


def test_validate_catches_broken_tessellations():
    t = square_sheet(3.0, 2.0, 0.5, 1.0)
    validate(t)
    cases = {
        "area": dict(cells=t.cells[:-1]),                                      # gap
        "counter-clockwise": dict(cells=(t.cells[0][::-1],) + t.cells[1:]),    # CW cell
        "shared_edges": dict(shared_edges=t.shared_edges[:-1],
                             shared_segments=t.shared_segments[:-1]),           # missing pair
        "shared_segments": dict(shared_segments=t.shared_segments[:, ::-1] + 0.1),
    }
    for message, change in cases.items():
        with pytest.raises(SheetError, match=message):
            validate(corrupt(t, **change))
    # a T-junction: one 2×1 cell under two 1×1 cells tiles the area but shares no whole edge
    cells = (np.array([[0, 0], [2, 0], [2, 1], [0, 1]], float),
             np.array([[0, 1], [1, 1], [1, 2], [0, 2]], float),
             np.array([[1, 1], [2, 1], [2, 2], [1, 2]], float))
    tee = corrupt(square_sheet(2.0, 2.0, 0.5, 1.0), cells=cells,
                  shared_edges=np.array([[1, 2]]),
                  shared_segments=np.array([[[1.0, 1.0], [1.0, 2.0]]]))
    with pytest.raises(SheetError, match="T-junction"):
        validate(tee)

"""Level-ice sheet tessellation: a convex 2-D region cut into convex cells (host side, numpy/scipy).

World frame (SPEC §1): x, y horizontal, z up, water surface at z = 0; lengths in metres. A sheet is
the region ``boundary`` (a rectangle ``origin .. origin + (length, width)`` or a convex polygon),
spanning ``z_bottom .. z_bottom + thickness``. Each 2-D cell is later extruded through the thickness
into a prism Q (SPEC §2) and every shared edge becomes a bonded face (SPEC §4).

The cells of a tessellation form a conforming planar mesh: neighbours share the very same vertices
(bit-identical coordinates), so a shared segment is the same for both cells, cells that touch only
at a point are not neighbours, and the cells tile the boundary without gaps or overlaps.
"""
from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from itertools import chain

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import Voronoi, cKDTree

DRAFT_FRACTION = 917.0 / 1025.0
"""Default draft / thickness of floating level ice: rho_ice / rho_water = 917 / 1025 ≈ 0.895."""

_MAX_ABSORB_PASSES = 20
_MIRROR_RADIUS = 3.0  # seeds closer than this many cell_size to a boundary line are mirrored
_SEED_MARGIN = 0.05  # initial seeds keep this many cell_size from the boundary


class SheetError(ValueError):
    """Invalid sheet input or a tessellation that cannot be made valid; names the field/cell."""


@dataclass(frozen=True, eq=False)
class SheetTessellation:
    """A sheet cut into convex cells (world x, y in metres; arrays are read-only).

    ``shared_segments[b]`` runs counter-clockwise about cell ``shared_edges[b, 0]`` (the lower
    index), so the unit normal from cell i to cell j is ``(dy, -dx) / |(dx, dy)|`` of that segment.
    ``removed_cells`` counts cells absorbed into their neighbours (too small or sliver),
    ``collapsed_edges`` the short edges collapsed to a point. Compare instances field by field.
    """

    cells: tuple
    z_bottom: float
    thickness: float
    shared_edges: np.ndarray
    shared_segments: np.ndarray
    kind: str
    seed: int | None
    boundary: np.ndarray
    removed_cells: int = 0
    collapsed_edges: int = 0

    def report(self) -> dict:
        """Cell statistics: areas [m²], equivalent diameters sqrt(4A/π) [m], angle [deg], edge [m]."""
        p, ptr = _flatten(self.cells)
        area, _, _ = _polygon_metrics(p, ptr)
        angle = _interior_angles(p, ptr)
        nxt = _ring_next(ptr)
        edge = np.linalg.norm(p[nxt] - p, axis=1)
        eq = np.sqrt(4.0 * area / math.pi)
        return {
            "kind": self.kind,
            "seed": self.seed,
            "cells": len(self.cells),
            "shared_edges": len(self.shared_edges),
            "area_min": float(area.min()),
            "area_mean": float(area.mean()),
            "area_max": float(area.max()),
            "area_std": float(area.std()),
            "eq_diameter_min": float(eq.min()),
            "eq_diameter_mean": float(eq.mean()),
            "eq_diameter_max": float(eq.max()),
            "min_interior_angle_deg": float(np.degrees(angle.min())),
            "shortest_edge": float(edge.min()),
            "removed_cells": int(self.removed_cells),
            "collapsed_edges": int(self.collapsed_edges),
        }

    def summary(self) -> str:
        """One-paragraph human-readable version of :meth:`report`."""
        r = self.report()
        seed = "" if r["seed"] is None else f" (seed {r['seed']})"
        return (
            f"{r['kind']} sheet{seed}: {r['cells']} cells, {r['shared_edges']} shared edges, "
            f"thickness {self.thickness:g} m from z = {self.z_bottom:g} m. Cell area "
            f"{r['area_min']:.4g} / {r['area_mean']:.4g} / {r['area_max']:.4g} m² (min/mean/max, "
            f"std {r['area_std']:.3g}); equivalent diameter {r['eq_diameter_min']:.4g} / "
            f"{r['eq_diameter_mean']:.4g} / {r['eq_diameter_max']:.4g} m; smallest interior angle "
            f"{r['min_interior_angle_deg']:.1f}°, shortest edge {r['shortest_edge']:.3g} m; "
            f"{r['removed_cells']} small/sliver cells absorbed, {r['collapsed_edges']} short edges "
            f"collapsed."
        )


# --------------------------------------------------------------------------- public builders


def square_sheet(length, width, thickness, cell_size, origin=(0.0, 0.0), z_bottom=None,
                 draft_fraction=DRAFT_FRACTION) -> SheetTessellation:
    """Grid of nx × ny rectangles, nx = round(length / cell_size), ny = round(width / cell_size).

    Cells are squares of side cell_size [m] when it divides length and width; otherwise each side is
    stretched so that a whole number of cells fits (by at most a factor 1 ± 1/(2n)).
    Cell index = iy * nx + ix.
    ``z_bottom`` [m] defaults to ``-draft_fraction * thickness`` (floating at equilibrium draft).
    """
    bnd = _Boundary(_rectangle(length, width, origin))
    thickness, z_bottom = _vertical(thickness, z_bottom, draft_fraction)
    s = _cell_size(cell_size, bnd)
    nx, ny = max(1, round(length / s)), max(1, round(width / s))
    ix, iy = np.meshgrid(np.arange(nx), np.arange(ny))
    corner = (iy * (nx + 1) + ix).ravel()
    idx = np.stack([corner, corner + 1, corner + nx + 2, corner + nx + 1], axis=1).ravel()
    gx, gy = np.meshgrid(np.arange(nx + 1) * (length / nx), np.arange(ny + 1) * (width / ny))
    xy = np.stack([gx.ravel(), gy.ravel()], axis=1) + bnd.verts[0]
    ptr = np.arange(0, 4 * nx * ny + 1, 4)
    return _finish(xy, ptr, idx, bnd, thickness, z_bottom, "square", None)


def hex_sheet(length, width, thickness, cell_size, origin=(0.0, 0.0), z_bottom=None,
              draft_fraction=DRAFT_FRACTION) -> SheetTessellation:
    """Pointy-top hexagons in rows along x, clipped to the rectangle through boundary cell centres.

    cell_size [m] is the centre spacing along a row (the flat-to-flat width); rows are
    cell_size·√3/2 apart. The first and last rows and the first and last cell of even rows are
    centred on the boundary, so clipped cells are half (corners: quarter) hexagons, all convex,
    with no slivers. The lattice is regular when length = n·cell_size and width = m·cell_size·√3/2;
    otherwise it is stretched to the nearest such n, m. Cells are listed row by row, x fastest.
    """
    bnd = _Boundary(_rectangle(length, width, origin))
    thickness, z_bottom = _vertical(thickness, z_bottom, draft_fraction)
    s = _cell_size(cell_size, bnd)
    n, m = max(1, round(length / s)), max(1, round(width / (s * math.sqrt(3.0) / 2.0)))
    # integer lattice: X in units of half the centre spacing, Y in units of a third of the row pitch
    centres = np.concatenate([
        np.stack([2 * np.arange(n + 1) if row % 2 == 0 else 2 * np.arange(n) + 1,
                  np.full(n + 1 - row % 2, 3 * row)], axis=1) for row in range(m + 1)])
    hexagon = np.array([[1, 1], [0, 2], [-1, 1], [-1, -1], [0, -2], [1, -1]])
    full = centres[:, None, :] + hexagon
    clamped = np.clip(full, (0, 0), (2 * n, 3 * m))
    cut = (clamped != full).any(axis=(1, 2))
    rings = [_simplify_integer_ring(r) if c else r for r, c in zip(clamped, cut)]
    counts = np.array([len(r) for r in rings])
    flat = np.concatenate(rings)
    keys, idx = np.unique(flat[:, 0] * (3 * m + 1) + flat[:, 1], return_inverse=True)
    unit = np.array([length / (2 * n), width / (3 * m)])
    xy = np.stack([keys // (3 * m + 1), keys % (3 * m + 1)], axis=1) * unit + bnd.verts[0]
    ptr = np.concatenate([[0], np.cumsum(counts)])
    return _finish(xy, ptr, idx.ravel(), bnd, thickness, z_bottom, "hex", None)


def voronoi_sheet(length, width, thickness, cell_size, seed, min_cell_size=None,
                  lloyd_iterations=5, boundary=None, origin=(0.0, 0.0), z_bottom=None,
                  min_edge_length=None, draft_fraction=DRAFT_FRACTION) -> SheetTessellation:
    """Voronoi cells of jittered seeds, clipped exactly to the boundary.

    cell_size [m]: seeds have density 1 / cell_size², so the mean cell area is about cell_size².
    Seeds start on a triangular lattice jittered by up to 0.3 spacing (``numpy.random.default_rng
    (seed)``), so about 0.4 spacing apart or more; ``lloyd_iterations`` Lloyd steps then move each
    seed to its cell centroid. Cells are clipped by mirroring seeds across the boundary lines, and
    vertices on the boundary are snapped onto it.
    Degenerate cells are repaired so every cell stays convex and the tiling gap- and overlap-free:
    a cell whose 4·area/perimeter is below ``min_cell_size`` [m] (default 0.3·cell_size; this
    bounds both the equivalent diameter sqrt(4A/π), which is never smaller, and slivers, for which
    it is twice the width) is absorbed by removing its seed and recomputing, so its neighbours
    (Voronoi cells, hence convex) take its area; edges shorter than ``min_edge_length`` [m]
    (default 1e-3·cell_size) are collapsed to a point (on the boundary when an end is on it). A
    collapse that would make a cell non-convex raises SheetError naming the cell.
    ``boundary``: optional convex polygon (k, 2) in world x, y [m] (either orientation) replacing
    the rectangle; then ``length`` and ``width`` must be None and ``origin`` is unused.
    Same seed and inputs ⇒ bit-identical tessellation (on the same numpy/scipy build).
    """
    if boundary is None:
        bnd = _Boundary(_rectangle(length, width, origin))
    else:
        if length is not None or width is not None:
            raise SheetError("length and width must be None when boundary is given "
                             f"(got length={length!r}, width={width!r})")
        bnd = _Boundary(boundary, "boundary")
    thickness, z_bottom = _vertical(thickness, z_bottom, draft_fraction)
    s = _cell_size(cell_size, bnd)
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or seed < 0:
        raise SheetError(f"seed must be an integer >= 0, got {seed!r}")
    if (isinstance(lloyd_iterations, bool) or not isinstance(lloyd_iterations, numbers.Integral)
            or lloyd_iterations < 0):
        raise SheetError(f"lloyd_iterations must be an integer >= 0, got {lloyd_iterations!r}")
    min_cell = 0.3 * s if min_cell_size is None else _in_range(
        "min_cell_size", min_cell_size, 0.0, s, f"[0, cell_size = {s:g}) m")
    min_edge = 1e-3 * s if min_edge_length is None else _in_range(
        "min_edge_length", min_edge_length, 0.0, 0.1 * s, f"[0, 0.1·cell_size = {0.1 * s:g}) m")
    if bnd.edge_lengths.min() <= min_edge:
        e = int(bnd.edge_lengths.argmin())
        raise SheetError(f"boundary edge {e} is {bnd.edge_lengths[e]:g} m long; boundary edges "
                         f"must be longer than min_edge_length = {min_edge:g} m")

    seeds = _initial_seeds(bnd, s, np.random.default_rng(int(seed)))
    for _ in range(lloyd_iterations):
        mesh = _clipped_voronoi(seeds, bnd, s, snap=False)
        seeds = _polygon_metrics(mesh.xy[mesh.idx], mesh.ptr)[2]
    removed = 0
    for _ in range(_MAX_ABSORB_PASSES):
        mesh = _clipped_voronoi(seeds, bnd, s, snap=True)
        area, perimeter, _ = _polygon_metrics(mesh.xy[mesh.idx], mesh.ptr)
        bad = 4.0 * area / perimeter < min_cell
        if not bad.any():
            break
        if bad.all():
            raise SheetError("every cell has 4·area/perimeter below min_cell_size = "
                             f"{min_cell:g} m; lower min_cell_size or cell_size")
        seeds = seeds[~bad]
        removed += int(bad.sum())
    else:
        c = int(np.flatnonzero(bad)[0])
        raise SheetError(f"cell {c}: 4·area/perimeter = {4 * area[c] / perimeter[c]:g} m is still "
                         f"below min_cell_size = {min_cell:g} m after {_MAX_ABSORB_PASSES} passes "
                         "of absorbing small cells")
    mesh, collapsed = _collapse_short_edges(mesh, bnd, min_edge)
    return _finish(mesh.xy, mesh.ptr, mesh.idx, bnd, thickness, z_bottom, "voronoi", int(seed),
                   removed, collapsed)


def validate(tess: SheetTessellation, rtol: float = 1e-9) -> None:
    """Raise SheetError unless ``tess`` is a valid tessellation of ``tess.boundary``.

    Checks: every cell convex and counter-clockwise; all vertices inside the boundary; total area
    equal to the boundary's to ``rtol``; vertices equal to within ``rtol``·sqrt(boundary area) are
    the same vertex, and on that mesh every edge is either on the boundary (used once) or shared
    by exactly two cells in opposite directions (so, with the area check, no gaps or overlaps and
    no T-junctions); ``shared_edges`` lists exactly these pairs once each, with i < j, and
    ``shared_segments`` their common segment.
    """
    bnd = _Boundary(tess.boundary, "tess.boundary")
    n_cells = len(tess.cells)
    short = [c for c, v in enumerate(tess.cells) if np.shape(v)[0] < 3 or np.shape(v)[1:] != (2,)]
    if short:
        raise SheetError(f"cell {short[0]} must be an (m, 2) array with m >= 3")
    p, ptr = _flatten(tess.cells)
    if not np.isfinite(p).all():
        raise SheetError("cells contain non-finite coordinates")
    tol = rtol * math.sqrt(bnd.area)
    cell_of = np.repeat(np.arange(n_cells), np.diff(ptr))
    area = _polygon_metrics(p, ptr)[0]
    nxt, prv = _ring_next(ptr), _ring_prev(ptr)
    e_in, e_out = p - p[prv], p[nxt] - p
    cross = e_in[:, 0] * e_out[:, 1] - e_in[:, 1] * e_out[:, 0]
    bent = cross < -rtol * np.linalg.norm(e_in, axis=1) * np.linalg.norm(e_out, axis=1)
    if bent.any() or (area <= 0).any():
        c = int(cell_of[bent][0]) if bent.any() else int(np.flatnonzero(area <= 0)[0])
        raise SheetError(f"cell {c} is not convex and counter-clockwise")
    outside = (bnd.signed_distance(p) < -tol).any(axis=1)
    if outside.any():
        raise SheetError(f"cell {int(cell_of[outside][0])} has a vertex outside the boundary")
    if abs(area.sum() - bnd.area) > rtol * bnd.area:
        raise SheetError(f"cell areas sum to {area.sum():.12g} m², boundary area is "
                         f"{bnd.area:.12g} m² (rtol {rtol:g})")

    pairs = cKDTree(p).query_pairs(tol, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(p),) * 2)
    vid = connected_components(graph, directed=False)[1]  # welded vertex ids
    a, b = vid, vid[nxt]
    if (a == b).any():
        raise SheetError(f"cell {int(cell_of[a == b][0])} has an edge shorter than {tol:g} m")
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    order = np.lexsort((hi, lo))
    same = (lo[order][1:] == lo[order][:-1]) & (hi[order][1:] == hi[order][:-1])
    if (same[1:] & same[:-1]).any():
        raise SheetError("an edge is used by more than two cells (overlap)")
    first, second = order[:-1][same], order[1:][same]
    if (a[first] != b[second]).any():
        k = int(np.flatnonzero(a[first] != b[second])[0])
        raise SheetError(f"cells {int(cell_of[first[k]])} and {int(cell_of[second[k]])} traverse "
                         "their shared edge in the same direction (overlap)")
    single = np.ones(len(p), bool)
    single[first] = single[second] = False
    on_line_a = np.abs(bnd.signed_distance(p[single])) <= tol
    on_line_b = np.abs(bnd.signed_distance(p[nxt][single])) <= tol
    loose = ~(on_line_a & on_line_b).any(axis=1)
    if loose.any():
        raise SheetError(f"cell {int(cell_of[single][loose][0])} has an interior edge shared with "
                         "no other cell (gap or T-junction)")

    ci, cj = cell_of[first], cell_of[second]
    key = np.minimum(ci, cj) * n_cells + np.maximum(ci, cj)
    rank = np.argsort(key)
    key = key[rank]
    if (ci == cj).any() or (key[1:] == key[:-1]).any():
        raise SheetError("a pair of cells shares more than one edge, or a cell borders itself")
    got = np.asarray(tess.shared_edges, dtype=np.int64)
    seg = np.asarray(tess.shared_segments, dtype=np.float64)
    if got.ndim != 2 or got.shape[1:] != (2,) or seg.shape != (len(got), 2, 2):
        raise SheetError("shared_edges must be (B, 2) and shared_segments (B, 2, 2)")
    got_key = np.minimum(got[:, 0], got[:, 1]) * n_cells + np.maximum(got[:, 0], got[:, 1])
    pos = np.minimum(np.searchsorted(key, got_key), len(key) - 1)
    if (len(got) != len(key) or (got[:, 0] >= got[:, 1]).any() or (key[pos] != got_key).any()
            or len(np.unique(got_key)) != len(got_key)):
        raise SheetError(f"shared_edges ({len(got)} rows) must list the {len(key)} pairs of cells "
                         "that share an edge, once each, as (i, j) with i < j")
    k = first[rank[pos]]
    ends = np.stack([p[k], p[nxt[k]]], axis=1)
    gap = np.minimum(np.abs(seg - ends).max(axis=(1, 2)),
                     np.abs(seg - ends[:, ::-1]).max(axis=(1, 2)))
    if (gap > tol).any():
        r = int(np.flatnonzero(gap > tol)[0])
        raise SheetError(f"shared_segments[{r}] is not the common edge of cells {tuple(got[r])}")


# --------------------------------------------------------------------------- input checks


class _Boundary:
    """Convex polygon, counter-clockwise; edge e runs verts[e] -> verts[e+1], line e is its line."""

    def __init__(self, poly, field="boundary"):
        v = np.array(poly, dtype=np.float64)
        if v.ndim != 2 or v.shape[1] != 2 or len(v) < 3 or not np.isfinite(v).all():
            raise SheetError(f"{field} must be a (k, 2) array of finite x, y [m] with k >= 3, "
                             f"got shape {v.shape}")
        if len(v) > 3 and np.array_equal(v[0], v[-1]):
            v = v[:-1]
        if _shoelace(v) < 0:
            v = v[::-1].copy()
        t = np.roll(v, -1, axis=0) - v
        self.edge_lengths = np.linalg.norm(t, axis=1)
        scale = self.edge_lengths.max()
        if self.edge_lengths.min() <= 1e-12 * scale:
            raise SheetError(f"{field} has a repeated vertex ({int(self.edge_lengths.argmin())})")
        tn = t / self.edge_lengths[:, None]
        tp = np.roll(tn, 1, axis=0)
        sin = tp[:, 0] * tn[:, 1] - tp[:, 1] * tn[:, 0]
        turning = np.arctan2(sin, (tp * tn).sum(axis=1)).sum()
        if (sin <= 1e-9).any():
            raise SheetError(f"{field} must be a strictly convex polygon; it is not convex (or has "
                             f"a straight angle) at vertex {int(np.argmin(sin))}")
        if abs(turning - 2 * math.pi) > 1e-6:
            raise SheetError(f"{field} must be a simple convex polygon; it winds "
                             f"{turning / (2 * math.pi):.0f} times (self-intersecting)")
        self.verts = v
        self.normals = np.stack([-tn[:, 1], tn[:, 0]], axis=1)  # inward unit normals
        self.offsets = (self.normals * v).sum(axis=1)
        self.area = _shoelace(v)
        self.min_width = float(self.signed_distance(v).max(axis=0).min())

    def signed_distance(self, x):
        """(n, k) distance of points x (n, 2) to each edge line [m], positive inside."""
        return x @ self.normals.T - self.offsets


def _rectangle(length, width, origin):
    length, width = _positive("length", length), _positive("width", width)
    o = np.asarray(origin, dtype=np.float64)
    if o.shape != (2,) or not np.isfinite(o).all():
        raise SheetError(f"origin must be two finite numbers (x, y) [m], got {origin!r}")
    return o + np.array([[0.0, 0.0], [length, 0.0], [length, width], [0.0, width]])


def _positive(field, value):
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise SheetError(f"{field} must be a finite number > 0 [m], got {value!r}") from None
    if not (math.isfinite(x) and x > 0):
        raise SheetError(f"{field} must be a finite number > 0 [m], got {value!r}")
    return x


def _in_range(field, value, lo, hi, text):
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise SheetError(f"{field} must be in {text}, got {value!r}") from None
    if not (lo <= x < hi):
        raise SheetError(f"{field} must be in {text}, got {value!r}")
    return x


def _cell_size(cell_size, bnd):
    s = _positive("cell_size", cell_size)
    if s > bnd.min_width * (1 + 1e-12):
        raise SheetError(f"cell_size must be in (0, {bnd.min_width:g}] m (the sheet's smallest "
                         f"width), got {cell_size!r}")
    return s


def _vertical(thickness, z_bottom, draft_fraction):
    h = _positive("thickness", thickness)
    if z_bottom is None:
        if not 0.0 <= draft_fraction <= 1.0:
            raise SheetError(f"draft_fraction must be in [0, 1], got {draft_fraction!r}")
        return h, -float(draft_fraction) * h
    try:
        z = float(z_bottom)
    except (TypeError, ValueError):
        z = math.nan
    if not math.isfinite(z):
        raise SheetError(f"z_bottom must be a finite number [m] or None, got {z_bottom!r}")
    return h, z


# --------------------------------------------------------------------------- flat polygon geometry
# Polygons are stored flat: vertices p (M, 2) of all cells in order; cell c is p[ptr[c]:ptr[c+1]].


def _shoelace(v):
    return 0.5 * float(np.sum(v[:, 0] * np.roll(v[:, 1], -1) - np.roll(v[:, 0], -1) * v[:, 1]))


def _ring_next(ptr):
    nxt = np.arange(1, ptr[-1] + 1)
    nxt[ptr[1:] - 1] = ptr[:-1]
    return nxt


def _ring_prev(ptr):
    prv = np.arange(-1, ptr[-1] - 1)
    prv[ptr[:-1]] = ptr[1:] - 1
    return prv


def _flatten(cells):
    counts = np.fromiter(map(len, cells), np.int64, len(cells))
    return np.concatenate(cells).astype(np.float64), np.concatenate([[0], np.cumsum(counts)])


def _polygon_metrics(p, ptr):
    """Area [m²], perimeter [m] and centroid (N, 2) [m] of each flat polygon (CCW ⇒ area > 0)."""
    counts = np.diff(ptr)
    ref = np.repeat(p[ptr[:-1]], counts, axis=0)  # per-cell origin: keeps shoelace well conditioned
    a = p - ref
    b = a[_ring_next(ptr)]
    cross = a[:, 0] * b[:, 1] - b[:, 0] * a[:, 1]
    start = ptr[:-1]
    area = 0.5 * np.add.reduceat(cross, start)
    perimeter = np.add.reduceat(np.linalg.norm(b - a, axis=1), start)
    moment = np.add.reduceat((a + b) * cross[:, None], start, axis=0)
    return area, perimeter, p[start] + moment / (6.0 * area[:, None])


def _interior_angles(p, ptr):
    """Interior angle [rad] at every flat vertex (π for a straight one)."""
    e_in, e_out = p - p[_ring_prev(ptr)], p[_ring_next(ptr)] - p
    cross = e_in[:, 0] * e_out[:, 1] - e_in[:, 1] * e_out[:, 0]
    return math.pi - np.arctan2(cross, (e_in * e_out).sum(axis=1))


def _simplify_integer_ring(ring):
    """Drop repeated and collinear vertices of a clamped integer polygon."""
    pts = [tuple(q) for q in ring]
    changed = True
    while changed:
        changed = False
        for k in range(len(pts)):
            a, b, c = pts[k - 1], pts[k], pts[(k + 1) % len(pts)]
            if b == a or (b[0] - a[0]) * (c[1] - b[1]) - (b[1] - a[1]) * (c[0] - b[0]) == 0:
                del pts[k]
                changed = True
                break
    return np.array(pts)


# --------------------------------------------------------------------------- Voronoi construction


@dataclass
class _Mesh:
    """Conforming polygon mesh: vertices xy (V, 2), cell c = xy[idx[ptr[c]:ptr[c+1]]] (CCW).

    on_line (V, 2): the boundary lines a vertex lies on (-1: none; two lines: a corner).
    """

    xy: np.ndarray
    ptr: np.ndarray
    idx: np.ndarray
    on_line: np.ndarray


def _initial_seeds(bnd, s, rng):
    """Jittered triangular lattice of density 1/s² over the boundary's bounding box, kept inside."""
    lo, hi = bnd.verts.min(axis=0), bnd.verts.max(axis=0)
    size = hi - lo
    rows = max(1, round(size[1] / (s * math.sqrt(math.sqrt(3.0) / 2.0))))
    dy = size[1] / rows
    cols = max(1, round(size[0] * dy / s**2))
    dx = size[0] / cols
    k, i = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
    pts = lo + np.stack([(i + 0.25 + 0.5 * (k % 2)) * dx, (k + 0.5) * dy], axis=-1).reshape(-1, 2)
    radius = 0.3 * min(dx, dy) * np.sqrt(rng.random(len(pts)))
    angle = 2.0 * math.pi * rng.random(len(pts))
    inside = (bnd.signed_distance(pts) >= 0).all(axis=1)
    pts = (pts + radius[:, None] * np.stack([np.cos(angle), np.sin(angle)], axis=1))[inside]
    margin = _SEED_MARGIN * s
    for normal, offset in zip(bnd.normals, bnd.offsets):  # pull seeds off the boundary lines
        d = pts @ normal - offset
        pts += np.maximum(margin - d, 0.0)[:, None] * normal
    pts = pts[(bnd.signed_distance(pts) >= 0.5 * margin).all(axis=1)]
    if len(pts) == 0:
        pts = np.mean(bnd.verts, axis=0, keepdims=True)
    return pts


def _clipped_voronoi(seeds, bnd, s, snap):
    """Voronoi cells of seeds (N, 2) clipped to the boundary, by mirroring seeds across its lines.

    For a convex region the mirrored seeds claim everything outside and nothing inside, so each
    seed's cell is exactly its clipped Voronoi cell; the ridge between a seed and its own mirror
    lies on the boundary line, and with ``snap`` its end vertices are projected onto that line
    (onto the corner where two lines meet). Only seeds within _MIRROR_RADIUS·s of a line are
    mirrored; if that leaves a cell crossing the boundary, every seed is mirrored instead.
    """
    n_seed = len(seeds)
    dist = bnd.signed_distance(seeds)
    scale = math.sqrt(bnd.area)
    for radius in (_MIRROR_RADIUS * s, np.inf):
        src, line = np.nonzero(dist < radius)
        mirrors = seeds[src] - 2.0 * dist[src, line][:, None] * bnd.normals[line]
        vor = Voronoi(np.concatenate([seeds, mirrors]))
        regions = [vor.regions[r] for r in vor.point_region[:n_seed]]
        counts = np.fromiter(map(len, regions), np.int64, n_seed)
        flat = np.fromiter(chain.from_iterable(regions), np.int64, int(counts.sum()))
        if (flat < 0).any():
            continue
        xy = vor.vertices.copy()
        on_line = np.full((len(xy), 2), -1, dtype=np.int64)
        if snap:
            _snap_to_boundary(vor, n_seed, src, line, bnd, xy, on_line)
        cell_of = np.repeat(np.arange(n_seed), counts)
        rel = xy[flat] - seeds[cell_of]
        flat = flat[np.lexsort((np.arctan2(rel[:, 1], rel[:, 0]), cell_of))]  # CCW about the seed
        used, idx = np.unique(flat, return_inverse=True)
        ptr = np.concatenate([[0], np.cumsum(counts)])
        mesh = _Mesh(xy[used], ptr, idx.ravel(), on_line[used])
        area = _polygon_metrics(mesh.xy[mesh.idx], ptr)[0]
        inside = (bnd.signed_distance(mesh.xy) >= -1e-9 * scale).all()
        if inside and abs(area.sum() - bnd.area) <= 1e-10 * bnd.area:
            return mesh
    raise SheetError("Voronoi clipping failed: cells do not tile the boundary (degenerate seeds?)")


def _snap_to_boundary(vor, n_seed, src, line, bnd, xy, on_line):
    """Project the ends of every ridge between a seed and its own mirror onto that line (in place)."""
    rp = vor.ridge_points
    rv = np.asarray(vor.ridge_vertices, dtype=np.int64)
    a, b = rp.min(axis=1), rp.max(axis=1)
    own = (a < n_seed) & (b >= n_seed)
    own[own] = src[b[own] - n_seed] == a[own]
    ridge_line = line[b[own] - n_seed]
    pairs = np.unique(np.stack([rv[own].ravel(), np.repeat(ridge_line, 2)], axis=1), axis=0)
    pairs = pairs[pairs[:, 0] >= 0]
    vert, first = np.unique(pairs[:, 0], return_index=True)
    n_lines = np.diff(np.append(first, len(pairs)))
    if (n_lines > 2).any():
        raise SheetError("Voronoi clipping failed: a vertex lies on more than two boundary lines")
    on_line[vert, 0] = pairs[first, 1]
    two = n_lines == 2
    on_line[vert[two], 1] = pairs[first[two] + 1, 1]
    one = vert[~two]
    e = on_line[one, 0]
    xy[one] -= (np.einsum("ij,ij->i", xy[one], bnd.normals[e]) - bnd.offsets[e])[:, None] \
        * bnd.normals[e]
    corner = vert[two]
    xy[corner] = bnd.verts[_corner_index(on_line[corner, 0], on_line[corner, 1], len(bnd.verts))]


def _corner_index(e1, e2, k):
    """Boundary vertex where lines e1 and e2 meet (they must be adjacent edges)."""
    lo, hi = np.minimum(e1, e2), np.maximum(e1, e2)
    if not ((hi - lo == 1) | ((lo == 0) & (hi == k - 1))).all():
        raise SheetError("Voronoi clipping failed: a vertex lies on two non-adjacent boundary "
                         "lines")
    return np.where(hi - lo == 1, hi, 0)


def _collapse_short_edges(mesh, bnd, min_edge):
    """Merge the end vertices of every edge shorter than min_edge [m]; returns (mesh, count).

    A group of merged vertices goes to the boundary corner it contains or meets, else to the mean
    of its vertices on the boundary line, else to its mean; every cell is then checked convex.
    """
    ptr, idx, xy = mesh.ptr, mesh.idx, mesh.xy
    nxt = _ring_next(ptr)
    a, b = idx, idx[nxt]
    short = np.linalg.norm(xy[a] - xy[b], axis=1) < min_edge
    if not short.any():
        return mesh, 0
    n_edges = len(np.unique(np.stack([np.minimum(a, b), np.maximum(a, b)], 1)[short], axis=0))
    graph = coo_matrix((np.ones(short.sum()), (a[short], b[short])), shape=(len(xy),) * 2)
    n_groups, group = connected_components(graph, directed=False)
    new_xy = np.zeros((n_groups, 2))
    new_xy[group] = xy
    new_line = np.full((n_groups, 2), -1, dtype=np.int64)
    new_line[group] = mesh.on_line
    sizes = np.bincount(group, minlength=n_groups)
    for g in np.flatnonzero(sizes > 1):
        members = np.flatnonzero(group == g)
        lines = np.unique(mesh.on_line[members])
        lines = lines[lines >= 0]
        if len(lines) == 0:
            new_xy[g], new_line[g] = xy[members].mean(axis=0), (-1, -1)
        elif len(lines) == 1:
            on = members[(mesh.on_line[members] >= 0).any(axis=1)]
            new_xy[g], new_line[g] = xy[on].mean(axis=0), (lines[0], -1)
        elif len(lines) == 2:
            new_xy[g] = bnd.verts[_corner_index(lines[:1], lines[1:], len(bnd.verts))[0]]
            new_line[g] = lines
        else:
            raise SheetError(f"short edges near boundary corners (< min_edge_length = {min_edge:g}"
                             " m) would merge two corners; lower min_edge_length")
    idx = group[idx]
    keep = idx != idx[nxt]
    cell_of = np.repeat(np.arange(len(ptr) - 1), np.diff(ptr))
    counts = np.bincount(cell_of[keep], minlength=len(ptr) - 1)
    if (counts < 3).any():
        c = int(np.flatnonzero(counts < 3)[0])
        raise SheetError(f"cell {c}: collapsing edges shorter than min_edge_length = {min_edge:g} m"
                         " leaves fewer than 3 vertices; lower min_edge_length or raise "
                         "min_cell_size")
    ptr = np.concatenate([[0], np.cumsum(counts)])
    idx = idx[keep]
    angle = _interior_angles(new_xy[idx], ptr)
    area = _polygon_metrics(new_xy[idx], ptr)[0]
    bent = angle > math.pi * (1 + 1e-12)
    if bent.any() or (area <= 0).any():
        c = int(np.repeat(np.arange(len(ptr) - 1), counts)[bent][0]) if bent.any() \
            else int(np.flatnonzero(area <= 0)[0])
        raise SheetError(f"cell {c}: collapsing edges shorter than min_edge_length = {min_edge:g} m"
                         " makes it non-convex; change min_edge_length or seed")
    used, idx = np.unique(idx, return_inverse=True)
    return _Mesh(new_xy[used], ptr, idx.ravel(), new_line[used]), n_edges


# --------------------------------------------------------------------------- assembly


def _finish(xy, ptr, idx, bnd, thickness, z_bottom, kind, seed, removed=0, collapsed=0):
    """Cells as read-only coordinate arrays plus adjacency from the mesh's shared vertex pairs."""
    n_cells = len(ptr) - 1
    nxt = _ring_next(ptr)
    a, b = idx, idx[nxt]
    cell_of = np.repeat(np.arange(n_cells), np.diff(ptr))
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    order = np.lexsort((hi, lo))
    same = (lo[order][1:] == lo[order][:-1]) & (hi[order][1:] == hi[order][:-1])
    first, second = order[:-1][same], order[1:][same]
    if (same[1:] & same[:-1]).any() or (a[first] != b[second]).any():
        raise SheetError(f"{kind} tessellation is not a valid tiling (overlapping cells)")
    ci, cj = cell_of[first], cell_of[second]
    edge = np.where((ci < cj)[:, None], np.stack([first, second], 1), np.stack([second, first], 1))
    pairs = np.stack([np.minimum(ci, cj), np.maximum(ci, cj)], axis=1)
    rank = np.lexsort((pairs[:, 1], pairs[:, 0]))
    pairs, edge = pairs[rank], edge[rank]
    if (pairs[1:] == pairs[:-1]).all(axis=1).any():
        raise SheetError(f"{kind} tessellation: a pair of cells shares more than one edge")
    segments = np.stack([xy[a[edge[:, 0]]], xy[b[edge[:, 0]]]], axis=1)
    cells = tuple(xy[idx[ptr[c]:ptr[c + 1]]] for c in range(n_cells))
    pairs = pairs.astype(np.int32)
    for arr in (*cells, pairs, segments, bnd.verts):
        arr.setflags(write=False)
    return SheetTessellation(cells=cells, z_bottom=float(z_bottom), thickness=float(thickness),
                             shared_edges=pairs, shared_segments=segments,
                             kind=kind, seed=seed, boundary=bnd.verts, removed_cells=removed,
                             collapsed_edges=collapsed)

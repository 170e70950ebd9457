"""Level-ice sheet → dilated elements (SPEC §2): every cell Q of a SheetTessellation, extruded
through the thickness, becomes one body whose base polyhedron is Q inset by the dilation radius r.

Identical cells (all cells of a square sheet, the full hexagons of a hex sheet, the half hexagons
of one boundary side, ...) share ONE ConvexShape, placed by translation: cells are grouped by
their vertex coordinates relative to their lexicographically smallest vertex, rounded to 1e-9 of
the cell size. Only the first cell of a group pays for the shape construction (~0.7 ms); the rest
are added in bulk (ModelBuilder.add_bodies). Bodies are added in Morton (Z-curve) order of the
cell centroids, so that neighbours in the sheet are near in memory (bonds are then sorted by their
bodies, see dpdem_warp.bonds).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import shapes as shp
from .sheet import SheetTessellation

_KEY_REL = 1e-9  # shape-sharing tolerance, relative to the mean cell size


def morton_order(xy: np.ndarray, bits: int = 21) -> np.ndarray:
    """Permutation sorting 2-D points (n, 2) along the Morton (Z-order) curve of their bounding box."""
    xy = np.asarray(xy, dtype=float)
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    scale = (2**bits - 1) / np.maximum(hi - lo, 1e-300)
    q = ((xy - lo) * scale).astype(np.uint64)

    def spread(v):
        v = v & np.uint64(0x1FFFFF)
        v = (v | (v << np.uint64(32))) & np.uint64(0x1F00000000FFFF)
        v = (v | (v << np.uint64(16))) & np.uint64(0x1F0000FF0000FF)
        v = (v | (v << np.uint64(8))) & np.uint64(0x100F00F00F00F00F)
        v = (v | (v << np.uint64(4))) & np.uint64(0x10C30C30C30C30C3)
        v = (v | (v << np.uint64(2))) & np.uint64(0x1249249249249249)
        return v

    code = spread(q[:, 0]) | (spread(q[:, 1]) << np.uint64(1))
    return np.argsort(code, kind="stable")


@dataclass
class SheetElements:
    """The bodies made from a sheet. ``body_ids[c]`` is the body of cell c; ``shape_of_cell[c]``
    indexes ``shapes``; ``order`` lists the cells in the order their bodies were added."""

    tess: SheetTessellation
    body_ids: np.ndarray
    shape_of_cell: np.ndarray
    shapes: list
    order: np.ndarray
    radius: float

    def report(self) -> dict:
        """Tessellation statistics (SheetTessellation.report) plus element counts and sizes."""
        r = dict(self.tess.report())
        vol = np.array([s.volume for s in self.shapes])[self.shape_of_cell]
        q_area = _areas(self.tess.cells)
        q_vol = q_area * self.tess.thickness
        r.update(
            elements=int(len(self.body_ids)),
            unique_shapes=int(len(self.shapes)),
            dilation_radius=float(self.radius),
            element_volume_min=float(vol.min()),
            element_volume_mean=float(vol.mean()),
            element_volume_max=float(vol.max()),
            fill_fraction_mean=float((vol / q_vol).mean()),  # dilated element volume / cell volume
            fill_fraction_min=float((vol / q_vol).min()),
        )
        return r


def _area(c):
    x, y = c[:, 0], c[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def _areas(cells):
    """Shoelace areas of many polygons (vectorised over the flattened vertex list)."""
    counts = np.fromiter((len(c) for c in cells), np.int64, len(cells))
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    p = np.concatenate(cells)
    nxt = np.arange(1, len(p) + 1)
    nxt[start + counts - 1] = start
    p = p - np.repeat(p[start], counts, axis=0)
    cross = p[:, 0] * p[nxt, 1] - p[nxt, 0] * p[:, 1]
    return 0.5 * np.add.reduceat(cross, start)


def _canonical_groups(cells, tol):
    """Group cells equal up to translation: (group id per cell, anchor vertex per cell (n, 2))."""
    n = len(cells)
    group = np.empty(n, dtype=np.int64)
    anchor = np.empty((n, 2))
    counts = np.fromiter((len(c) for c in cells), np.int64, n)
    next_id = 0
    for m in np.unique(counts):
        idx = np.flatnonzero(counts == m)
        stack = np.stack([cells[c] for c in idx])  # (k, m, 2), counter-clockwise
        # start each ring at its lexicographically smallest vertex (x within tol, then y)
        xmin = stack[:, :, 0].min(axis=1, keepdims=True)
        y = np.where(stack[:, :, 0] <= xmin + tol, stack[:, :, 1], np.inf)
        first = np.argmin(y, axis=1)
        roll = (first[:, None] + np.arange(m)[None, :]) % m
        ring = np.take_along_axis(stack, roll[:, :, None], axis=1)
        a = ring[:, 0, :]
        rel = np.round((ring - a[:, None, :]) / tol).astype(np.int64).reshape(len(idx), -1)
        _, inv = np.unique(rel, axis=0, return_inverse=True)
        group[idx] = next_id + inv.ravel()
        anchor[idx] = a
        next_id += int(inv.max()) + 1
    return group, anchor


def add_sheet(builder, tess: SheetTessellation, radius: float, material: int = 0, kind="dynamic",
              share_shapes: bool = True, spatial_order: bool = True, name_prefix: str = "ice",
              cell_order=None) -> SheetElements:
    """Add one body per cell of ``tess`` to ``builder``; returns the SheetElements map.

    radius: dilation radius r [m] (0 <= r < inradius of every cell, else ShapeError naming the
    cell); material: builder material index; kind: one body kind for all cells or one per cell
    ("dynamic", "fixed", "kinematic"); share_shapes: one ConvexShape per group of identical cells;
    spatial_order: add the bodies in Morton order of the cell centroids (else tessellation
    order); cell_order: an explicit permutation of the cells to add them in (overrides
    spatial_order; e.g. random order for benchmarks).
    """
    cells = tess.cells
    n = len(cells)
    kinds = np.array([kind] * n if isinstance(kind, str) else list(kind), dtype=object)
    if len(kinds) != n:
        raise ValueError(f"add_sheet: {len(kinds)} kinds for {n} cells")
    z0, z1 = tess.z_bottom, tess.z_bottom + tess.thickness
    size = math.sqrt(abs(sum(_area(c) for c in cells[: min(n, 64)])) / min(n, 64))
    if share_shapes:
        group, anchor = _canonical_groups(cells, _KEY_REL * size)
    else:
        group, anchor = np.arange(n), np.array([c[0] for c in cells])
    counts = np.fromiter((len(c) for c in cells), np.int64, n)
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    centroid = np.add.reduceat(np.concatenate(cells), start, axis=0) / counts[:, None]  # vertex means
    if cell_order is not None:
        order = np.asarray(cell_order, dtype=np.int64)
        if sorted(order.tolist()) != list(range(n)):
            raise ValueError("add_sheet: cell_order must be a permutation of the cell indices")
    else:
        order = morton_order(centroid) if spatial_order else np.arange(n)
    shape_of_group: dict[int, int] = {}
    ref_anchor: dict[int, np.ndarray] = {}
    shape_list: list = []
    shape_of_cell = np.empty(n, dtype=np.int64)
    for c in order:  # shapes are made in body order so that shape ids follow the sheet
        g = int(group[c])
        if g not in shape_of_group:
            try:
                s = shp.extruded_polygon(cells[c], z0, z1, radius, name=f"{name_prefix}_cell{c}")
            except shp.ShapeError as e:
                raise shp.ShapeError(f"sheet cell {c}: {e}") from None
            shape_of_group[g] = len(shape_list)
            ref_anchor[g] = anchor[c]
            shape_list.append(s)
        shape_of_cell[c] = shape_of_group[g]
    # one bulk call: bodies in `order`, each placed by the translation of its group's anchor
    offset = anchor[order] - np.array([ref_anchor[int(g)] for g in group[order]])
    pos = np.column_stack([offset, np.zeros(n)])
    body_ids = np.empty(n, dtype=np.int64)
    body_ids[order] = builder.add_bodies(shape_list, pos, material=material, kind=[str(k) for k in kinds[order]],
                                         name_prefix=name_prefix, shape_index=shape_of_cell[order])
    # name bodies by cell
    for c in range(n):
        builder.bodies[body_ids[c]]["name"] = f"{name_prefix}_{c}"
    return SheetElements(tess=tess, body_ids=body_ids, shape_of_cell=shape_of_cell, shapes=shape_list,
                         order=np.asarray(order), radius=float(radius))

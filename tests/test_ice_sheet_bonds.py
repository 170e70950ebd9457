"""Sheet → elements (dpdem_warp.ice_sheet) and bond construction (dpdem_warp.bonds, host side):
shared shapes, Morton order, element placement, face geometry, both bond-point placements,
adjacency handed to the contact pipeline."""
import math
import os
import sys
import time

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

sys.path.insert(0, os.path.dirname(__file__))
from bond_scenes import RADIUS, bond_material, build  # noqa: E402

from dpdem_warp import shapes  # noqa: E402
from dpdem_warp.bonds import BondError, BondSet  # noqa: E402
from dpdem_warp.builder import ModelBuilder  # noqa: E402
from dpdem_warp.ice_sheet import add_sheet, morton_order  # noqa: E402
from dpdem_warp.materials import Material  # noqa: E402
from dpdem_warp.sheet import hex_sheet, square_sheet, voronoi_sheet  # noqa: E402
from dpdem_warp.simulator import Simulator  # noqa: E402


def _builder():
    b = ModelBuilder(gravity=(0.0, 0.0, 0.0))
    b.add_material(Material("ice", 900.0, 5e9, 0.3))
    return b


def _world_base_vertices(b, body):
    d = b.bodies[body]
    s = b.shapes[d["shape"]]
    return Rotation.from_quat(d["q"]).apply(np.array(s.vertices)) + d["x"]


@pytest.mark.parametrize("kind", ["square", "hex", "voronoi"])
def test_elements_fill_their_cells(kind):
    """Every body is its cell inset by r: its base polyhedron's vertices lie r inside the cell's
    side lines and r inside the top and bottom; identical cells share one shape."""
    gen = {"square": lambda: square_sheet(6.0, 4.0, 0.5, 1.0),
           "hex": lambda: hex_sheet(6.0, 4.0, 0.5, 1.0),
           "voronoi": lambda: voronoi_sheet(6.0, 4.0, 0.5, 1.0, seed=2)}[kind]
    tess = gen()
    b = _builder()
    els = add_sheet(b, tess, RADIUS, 0)
    assert len(b.bodies) == len(tess.cells)
    n_shapes = {"square": 1, "hex": None, "voronoi": len(tess.cells)}[kind]
    if n_shapes is not None:
        assert len(els.shapes) == n_shapes
    else:  # full hexagons, half hexagons of the 4 sides, 4 corner pieces
        assert len(els.shapes) <= 12
    for c in range(len(tess.cells)):
        v = _world_base_vertices(b, els.body_ids[c])
        poly = tess.cells[c]
        # distance of every base vertex to each side line of the cell: >= r, and = r for the
        # vertices of the inset side (1e-9: float64 placement by translation of a shared shape)
        side = np.roll(poly, -1, axis=0) - poly
        nrm = np.column_stack([side[:, 1], -side[:, 0]]) / np.linalg.norm(side, axis=1)[:, None]
        dist = (poly[None, :, :] - v[:, None, :2]) @ np.eye(2)
        d = np.einsum("vkj,kj->vk", dist, nrm)  # outward normal: positive inside
        assert d.min() == pytest.approx(RADIUS, abs=1e-9)
        assert np.allclose(d.min(axis=0), RADIUS, atol=1e-9)
        assert v[:, 2].min() == pytest.approx(tess.z_bottom + RADIUS, abs=1e-12)
        assert v[:, 2].max() == pytest.approx(tess.z_bottom + tess.thickness - RADIUS, abs=1e-12)
    rep = els.report()
    assert rep["elements"] == len(tess.cells) and rep["unique_shapes"] == len(els.shapes)
    assert 0.99 < rep["fill_fraction_min"] <= rep["fill_fraction_mean"] < 1.0


def test_spatial_order_and_build_time():
    """Bodies in Morton order: bonded neighbours are near in memory; a 40 000-cell square sheet
    builds (elements + bonds) in a few seconds with one shared shape."""
    tess = square_sheet(200.0, 200.0, 0.5, 1.0)
    t0 = time.perf_counter()
    b = _builder()
    els = add_sheet(b, tess, RADIUS, 0)
    bonds = BondSet.from_sheet(b, tess, els.body_ids, bond_material(), "moment")
    elapsed = time.perf_counter() - t0
    assert len(els.shapes) == 1
    # measured 1.3 s here (mostly the per-body dicts of ModelBuilder); 1e6 elements: ~35 s
    assert elapsed < 20.0
    gap = np.abs(bonds.j.astype(np.int64) - bonds.i)
    # row-major (unsorted) order would put the y-neighbours 200 apart; Morton keeps the median
    # gap small and bonds sorted by their first body
    assert np.median(gap) <= 3 and np.percentile(gap, 90) < 200
    assert (np.diff(bonds.i) >= 0).all()
    perm = morton_order(np.random.default_rng(0).random((1000, 2)))
    assert sorted(perm) == list(range(1000))


def test_face_geometry_from_sheet():
    """Square cells: A = cell × h, L_c = centre distance, h_i = h_j, normals ⊥ to the shared
    edge, point areas A/4; hex cells: A = side × h, L_c = centre spacing."""
    s = build(square_sheet(4.0, 3.0, 0.5, 1.0), bond_material())
    bd = s.bonds
    x = s.state.x.numpy()
    np.testing.assert_allclose(bd.area, 0.5, rtol=1e-12)
    np.testing.assert_allclose(bd.lc, np.linalg.norm(x[bd.j] - x[bd.i], axis=1), rtol=1e-12)
    np.testing.assert_allclose(bd.h_i, bd.h_j, rtol=1e-9)
    np.testing.assert_allclose(np.einsum("kj,kj->k", bd.normal, x[bd.j] - x[bd.i]), bd.lc, rtol=1e-12)
    np.testing.assert_allclose(np.add.reduceat(bd.point_area, bd.pstart[:-1]), bd.area, rtol=1e-12)
    h = hex_sheet(4.0, 4 * math.sqrt(3.0) / 2, 0.5, 1.0)  # a regular lattice (4 rows)
    s2 = build(h, bond_material())
    full = np.isclose(s2.bonds.area, 0.5 / math.sqrt(3.0))  # side of a unit hexagon: 1/√3
    assert full.sum() > 10
    np.testing.assert_allclose(s2.bonds.lc[full & np.isclose(s2.bonds.lc, 1.0, atol=1e-3)], 1.0, rtol=1e-9)


def _second_moment_about(points, weights, c):
    r = points - c
    return np.einsum("k,ki,kj->ij", weights, r, r)


@pytest.mark.parametrize("sides", [3, 4, 5, 7])
def test_moment_placement_reproduces_face_moments(sides):
    """`moment` points reproduce area, centroid and the full second-moment tensor of any convex
    face polygon (here irregular, tilted ones, bonded between two boxes); `corners` are the
    corners and give the polygon's corner moments (3 I for a rectangle)."""
    rng = np.random.default_rng(sides)
    ang = np.sort(rng.uniform(0, 2 * math.pi, sides))
    rad = rng.uniform(0.3, 0.5, sides)
    poly2 = np.column_stack([rad * np.cos(ang), 0.7 * rad * np.sin(ang)])
    rot = Rotation.from_rotvec([0.3, -0.2, 0.5])
    face = rot.apply(np.column_stack([np.zeros(sides), poly2]))  # in the plane x = 0, tilted
    n = rot.apply([1.0, 0.0, 0.0])
    b = _builder()
    box = shapes.box((1.0, 1.0, 1.0), 0.02)
    b.add_body(box, 0, position=tuple(-0.5 * n), orientation=tuple(rot.as_quat()))
    b.add_body(box, 0, position=tuple(0.5 * n), orientation=tuple(rot.as_quat()))
    out = {}
    for placement in ("moment", "corners"):
        bd = BondSet.from_faces(b, [(0, 1)], [face], bond_material(), placement)
        A, c, P, w = bd.area[0], bd.centroid[0], bd.point_world, bd.point_area
        # polygon reference by an independent fan over the 2-D coordinates
        x, y = poly2[:, 0], poly2[:, 1]
        cr = x * np.roll(y, -1) - np.roll(x, -1) * y
        a2 = 0.5 * cr.sum()
        cx = ((x + np.roll(x, -1)) * cr).sum() / (6 * a2)
        cy = ((y + np.roll(y, -1)) * cr).sum() / (6 * a2)
        ixx = ((y**2 + y * np.roll(y, -1) + np.roll(y, -1) ** 2) * cr).sum() / 12 - a2 * cy**2
        iyy = ((x**2 + x * np.roll(x, -1) + np.roll(x, -1) ** 2) * cr).sum() / 12 - a2 * cx**2
        ixy = ((x * np.roll(y, -1) + 2 * x * y + 2 * np.roll(x, -1) * np.roll(y, -1) + np.roll(x, -1) * y) * cr).sum() / 24 \
            - a2 * cx * cy
        J2 = np.array([[iyy, ixy], [ixy, ixx]])  # ∫ (u, v)(u, v)ᵀ dA about the centroid, u = x, v = y
        E = rot.apply(np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]))  # the plane's axes in world
        J_ref = E.T @ J2 @ E
        assert A == pytest.approx(a2, rel=1e-12)
        np.testing.assert_allclose(c, rot.apply([0.0, cx, cy]), atol=1e-12)
        np.testing.assert_allclose(bd.normal[0], n, atol=1e-12)
        assert w.sum() == pytest.approx(A, rel=1e-12)
        out[placement] = (P, w, c, J_ref)
    P, w, c, J_ref = out["moment"]
    np.testing.assert_allclose((w[:, None] * P).sum(0) / w.sum(), c, atol=1e-12)
    np.testing.assert_allclose(_second_moment_about(P, w, c), J_ref, atol=1e-12)
    Pc = out["corners"][0]
    np.testing.assert_allclose(Pc, face, atol=1e-12)


def test_rectangle_points_are_gauss_points():
    s = build(square_sheet(2.0, 1.0, 1.0, 1.0, z_bottom=-0.5), bond_material())
    P = s.bonds.point_world
    g = 0.5 / math.sqrt(3.0)
    np.testing.assert_allclose(np.sort(np.abs(P[:, 1] - 0.5)), np.full(4, g), atol=1e-12)
    np.testing.assert_allclose(np.sort(np.abs(P[:, 2])), np.full(4, g), atol=1e-12)
    np.testing.assert_allclose(P[:, 0], 1.0, atol=1e-12)


def test_bond_input_errors():
    b = _builder()
    box = shapes.box((1.0, 1.0, 1.0), 0.02)
    b.add_body(box, 0, position=(0.0, 0.0, 0.0))
    b.add_body(box, 0, position=(1.0, 0.0, 0.0))
    sq = np.array([[0.5, -0.5, -0.5], [0.5, 0.5, -0.5], [0.5, 0.5, 0.5], [0.5, -0.5, 0.5]])
    with pytest.raises(BondError, match="placement"):
        BondSet.from_faces(b, [(0, 1)], [sq], bond_material(), "gauss")
    with pytest.raises(BondError, match="separate"):
        BondSet.from_faces(b, [(0, 1)], [sq + [1.0, 0, 0]], bond_material(), "moment")
    bent = sq.copy()
    bent[2, 0] += 0.1
    with pytest.raises(BondError, match="planar"):
        BondSet.from_faces(b, [(0, 1)], [bent], bond_material(), "moment")
    with pytest.raises(BondError, match="two bonds"):
        BondSet.from_faces(b, [(0, 1), (1, 0)], [sq, sq], bond_material(), "moment")
    with pytest.raises(BondError, match="sigma_t"):
        BondSet.from_faces(b, [(0, 1)], [sq], bond_material(sigma_t=-1.0), "moment")
    model, _ = b.finalize("cpu")
    with pytest.raises(BondError, match=r"precision='half' must be one of \('float64', 'mixed'\)"):
        BondSet.from_faces(b, [(0, 1)], [sq], bond_material(), "moment").finalize(model, precision="half")


def test_contact_pipeline_sees_the_bonds():
    """model.extras holds the adjacency and the intact counts before the Simulator is built;
    every bonded neighbour pair in the pair list carries its bond index (so contact is skipped
    while the bond has an intact point)."""
    s = build(voronoi_sheet(4.0, 3.0, 0.5, 1.0, seed=5), bond_material())
    assert s.model.extras["bond_intact"] is s.phase.arrays.intact
    sim = Simulator(s.model, s.state, phases=[s.phase])
    c = sim.collision
    M = c.M
    count, other, bond = c.pairs.count.numpy(), c.pairs.other.numpy(), c.pairs.bond.numpy()
    pairs = {}
    for a in range(s.model.n_bodies):
        for k in range(count[a]):
            pairs[(a, int(other[a * M + k]))] = int(bond[a * M + k])
    for bidx, (i, j) in enumerate(zip(s.bonds.i, s.bonds.j)):
        assert pairs[(int(i), int(j))] == bidx
    # a few steps at rest: bonded faces touch exactly (overlap 0), nothing moves
    sim.run(20)
    assert np.abs(s.state.v.numpy()).max() < 1e-9

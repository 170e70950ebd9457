"""Tests of dpdem_warp.shapes: topology of P, exact mass properties, body frame, input checks.

References are independent of the module: closed forms (rounded box, 2-D slices of a rounded
prism integrated through the thickness), trimesh's exact polyhedral mass properties, rigorous
ball bounds, and fine polyhedral hulls of P ⊕ icosphere.
"""
import time

import numpy as np
import pytest
import scipy.optimize
import scipy.spatial
import trimesh

from dpdem_warp import shapes
from dpdem_warp.shapes import ShapeError


def world_inertia(shape):
    """Inertia tensor per unit density about the COM, in input axes [m^5]."""
    return shape.rotation @ np.diag(shape.inertia_unit) @ shape.rotation.T


def input_vertices(shape):
    return shape.vertices @ shape.rotation.T + shape.com


def check_structure(shape):
    """P is a closed convex polyhedron whose fields agree with each other."""
    v, n, d = shape.vertices, shape.face_normals, shape.face_offsets
    size = shape.bounding_radius
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-14, rtol=0)
    # every vertex inside every face plane, and the face's own vertices on it (round-off level)
    assert (v @ n.T - d).max() <= 1e-12 * size
    for f, face in enumerate(shape.faces):
        assert len(face) >= 3 and len(set(face.tolist())) == len(face)
        assert np.abs(v[face] @ n[f] - d[f]).max() <= 1e-12 * size
        p = v[face]
        newell = np.cross(p, np.roll(p, -1, axis=0)).sum(axis=0)  # 2 × area × normal if CCW
        assert newell @ n[f] > 0 and np.allclose(newell / np.linalg.norm(newell), n[f], atol=1e-12)
    # each edge once, its endpoints consecutive in both of its faces, faces not coplanar
    keys = {tuple(sorted(e)) for e in shape.edges.tolist()}
    assert len(keys) == len(shape.edges) == sum(len(f) for f in shape.faces) // 2
    for (a, b), (f0, f1) in zip(shape.edges.tolist(), shape.edge_faces.tolist()):
        assert f0 != f1 and n[f0] @ n[f1] < 1 - 1e-12
        for f in (f0, f1):
            face = shape.faces[f].tolist()
            i = face.index(a)
            assert b in (face[i - 1], face[(i + 1) % len(face)])
    assert len(v) - len(shape.edges) + len(shape.faces) == 2  # Euler
    assert shape.edges.dtype == np.int32 and shape.edge_faces.dtype == np.int32
    assert np.allclose(shape.rotation.T @ shape.rotation, np.eye(3), atol=1e-14, rtol=0)
    assert np.linalg.det(shape.rotation) == pytest.approx(1.0, abs=1e-14)
    assert shape.bounding_radius == pytest.approx(np.linalg.norm(v, axis=1).max() + shape.radius, rel=1e-15)
    assert not shape.vertices.flags.writeable


def check_inside_q(shape, q_normals, q_offsets):
    """P = Q ⊖ B_r: every P vertex at least r inside every plane of Q, and each face of P exactly r."""
    depth = q_offsets[:, None] - q_normals @ input_vertices(shape).T  # (planes, vertices)
    size = shape.bounding_radius
    assert depth.min() >= shape.radius - 1e-12 * size
    world_normals = shape.face_normals @ shape.rotation.T
    for normal in world_normals:
        plane = np.argmax(q_normals @ normal)
        assert q_normals[plane] @ normal == pytest.approx(1.0, abs=1e-12)
        assert depth[plane].min() == pytest.approx(shape.radius, abs=1e-12 * size)


def steiner_volume(shape):
    """V_P + S_P r + (r²/2) Σ L_e θ_e + (4/3) π r³ from the exposed fields only."""
    hull = trimesh.convex.convex_hull(shape.vertices)
    n = shape.face_normals
    e = shape.vertices[shape.edges[:, 1]] - shape.vertices[shape.edges[:, 0]]
    cos = np.einsum("ij,ij->i", n[shape.edge_faces[:, 0]], n[shape.edge_faces[:, 1]])
    r = shape.radius
    edge_term = np.sum(np.linalg.norm(e, axis=1) * np.arccos(np.clip(cos, -1, 1)))
    return hull.volume + hull.area * r + r * r / 2 * edge_term + 4 / 3 * np.pi * r**3


# ---------------------------------------------------------------- rounded box: exact closed form


def rounded_box_reference(size, r):
    """Box P (half sizes a, b, c) + 6 slabs + 12 quarter cylinders + 8 sphere octants, about the centre.

    Returns volume and diagonal inertia (the pieces are symmetric, off-diagonals vanish).
    """
    h = np.asarray(size, dtype=float) / 2 - r
    m_total = 0.0
    second = np.zeros(3)  # ∫ x_i² dV
    core = 8 * h.prod()
    m_total += core
    second += core * h**2 / 3
    for axis in range(3):
        others = [k for k in range(3) if k != axis]
        # two slabs on the ±axis faces: [h, h + r] along axis, full core extent across
        slab = r * 4 * h[others].prod()
        m_total += 2 * slab
        second[axis] += 2 * slab * ((h[axis] + r / 2) ** 2 + r * r / 12)
        second[others] += 2 * slab * h[others] ** 2 / 3
        # four quarter cylinders along `axis`, at (±h_j, ±h_k) across; quarter disc: centroid 4r/(3π),
        # ∫ η² dA per unit area = r²/4 about the apex (as for the full disc)
        quarter = np.pi * r * r / 4 * 2 * h[axis]
        m_total += 4 * quarter
        second[axis] += 4 * quarter * h[axis] ** 2 / 3
        second[others] += 4 * quarter * (h[others] ** 2 + 2 * h[others] * 4 * r / (3 * np.pi) + r * r / 4)
    # eight octants of a ball: centroid 3r/8 along each axis, ∫ ξ² dV per unit volume = r²/5
    octant = np.pi * r**3 / 6
    m_total += 8 * octant
    second += 8 * octant * (h**2 + 2 * h * 3 * r / 8 + r * r / 5)
    return m_total, second.sum() - second


@pytest.mark.parametrize("size, r", [((1.0, 1.0, 1.0), 0.1), ((2.0, 1.2, 0.5), 0.2), ((0.6, 3.0, 0.9), 0.29)])
def test_rounded_box_matches_closed_form(size, r):
    shape = shapes.box(size, r, name="b")
    check_structure(shape)
    volume, inertia = rounded_box_reference(size, r)
    # both exact: only round-off (~1e-15) separates them; any wrong term is O(r/size) >= 1e-2
    assert shape.volume == pytest.approx(volume, rel=1e-12)
    assert shape.inertia_unit == pytest.approx(inertia, rel=1e-12)
    assert np.abs(shape.com).max() <= 1e-15 * max(size)
    # box axes kept (distinct moments: aligned, not permuted; equal moments: identity choice)
    assert np.abs(shape.rotation - np.eye(3)).max() <= 1e-14
    assert len(shape.vertices) == 8 and len(shape.faces) == 6 and len(shape.edges) == 12
    assert all(len(f) == 4 for f in shape.faces)
    assert shape.inradius == pytest.approx(min(size) / 2, rel=1e-15)
    assert shape.volume == pytest.approx(steiner_volume(shape), rel=1e-12)
    corner = np.array(size) / 2 - r
    assert np.abs(np.abs(shape.vertices) - corner).max() <= 1e-15 * max(size)


# ---------------------------------------------------------------- extruded polygon: exact 2-D slices


def polygon_moments(p):
    """Area, ∫x dA (2,), ∫x xᵀ dA (2,2) of a CCW polygon (m,2) (shoelace formulas)."""
    q = np.roll(p, -1, axis=0)
    c = p[:, 0] * q[:, 1] - q[:, 0] * p[:, 1]
    area = c.sum() / 2
    first = np.array([((p[:, 0] + q[:, 0]) * c).sum(), ((p[:, 1] + q[:, 1]) * c).sum()]) / 6
    xx = ((p[:, 0] ** 2 + p[:, 0] * q[:, 0] + q[:, 0] ** 2) * c).sum() / 12
    yy = ((p[:, 1] ** 2 + p[:, 1] * q[:, 1] + q[:, 1] ** 2) * c).sum() / 12
    xy = ((p[:, 0] * q[:, 1] + 2 * p[:, 0] * p[:, 1] + 2 * q[:, 0] * q[:, 1] + q[:, 0] * p[:, 1]) * c).sum() / 24
    return area, first, np.array([[xx, xy], [xy, yy]])


def rounded_polygon_moments(p, rho):
    """Moments of the 2-D slice p ⊕ disc(rho): polygon + edge rectangles + corner circular sectors."""
    area, first, second = polygon_moments(p)
    q = np.roll(p, -1, axis=0)
    side = q - p
    normal = np.column_stack([side[:, 1], -side[:, 0]]) / np.linalg.norm(side, axis=1)[:, None]
    for i in range(len(p)):
        a, f, s = polygon_moments(np.array([p[i], p[i] + rho * normal[i], q[i] + rho * normal[i], q[i]]))
        area, first, second = area + a, first + f, second + s
        # sector at corner q[i] from the normal of side i to that of side i+1 (angles α0 -> α1)
        a0 = np.arctan2(normal[i, 1], normal[i, 0])
        a1 = a0 + np.arccos(np.clip(normal[i] @ normal[(i + 1) % len(p)], -1, 1))
        span = a1 - a0
        sa = rho * rho * span / 2
        fa = rho**3 / 3 * np.array([np.sin(a1) - np.sin(a0), np.cos(a0) - np.cos(a1)])
        d2 = (np.sin(2 * a1) - np.sin(2 * a0)) / 4
        cs = (np.sin(a1) ** 2 - np.sin(a0) ** 2) / 2
        s2 = rho**4 / 4 * np.array([[span / 2 + d2, cs], [cs, span / 2 - d2]])
        c = q[i]
        area += sa
        first = first + sa * c + fa
        second = second + sa * np.outer(c, c) + np.outer(c, fa) + np.outer(fa, c) + s2
    return area, first, second


def chebyshev_circle(polygon):
    """Largest inscribed circle (centre, radius) of a convex polygon by linear programming (HiGHS)."""
    eq = scipy.spatial.ConvexHull(polygon).equations  # n·x + c <= 0 with |n| = 1
    lp = scipy.optimize.linprog([0, 0, -1], A_ub=np.column_stack([eq[:, :2], np.ones(len(eq))]), b_ub=-eq[:, 2],
                                bounds=[(None, None)] * 2 + [(0, None)], method="highs")
    return lp.x[:2], lp.x[2]


def inset_polygon(polygon, r):
    """Q's polygon inset by r, by scipy's 2-D half-space intersection (CCW, any input orientation)."""
    halfspaces = scipy.spatial.ConvexHull(polygon).equations.copy()
    halfspaces[:, 2] += r
    inner = scipy.spatial.HalfspaceIntersection(halfspaces, chebyshev_circle(polygon)[0]).intersections
    inner = inner[scipy.spatial.ConvexHull(inner).vertices]  # CCW, duplicates dropped
    return inner


def extruded_reference(polygon, z_bottom, z_top, r):
    """Volume, COM and inertia tensor (input axes) of the rounded prism, by slices z ↦ p ⊕ disc(ρ(z)).

    Middle: ρ = r over [z_bottom + r, z_top − r]. Caps: ρ = r cos φ at z = z_top − r + r sin φ (and
    mirrored), dz = r cos φ dφ; every slice moment is a polynomial in cos φ, sin φ, so 40-point
    Gauss-Legendre in φ is exact to round-off.
    """
    origin = polygon.mean(axis=0)
    p = inset_polygon(polygon - origin, r)
    zc, half = (z_top + z_bottom) / 2, (z_top - z_bottom) / 2 - r
    nodes, weights = np.polynomial.legendre.leggauss(40)
    phi, wphi = (nodes + 1) * np.pi / 4, weights * np.pi / 4
    zs = [0.0]
    ws = [2 * half]  # middle slab: constant slice, z integrated exactly below
    rhos = [r]
    for sign in (1, -1):
        zs += list(sign * (half + r * np.sin(phi)))
        ws += list(wphi * r * np.cos(phi))
        rhos += list(r * np.cos(phi))
    m0, m1, m2 = 0.0, np.zeros(3), np.zeros((3, 3))
    for k, (z, w, rho) in enumerate(zip(zs, ws, rhos)):
        a, f, s = rounded_polygon_moments(p, rho)
        z1, z2 = (0.0, half * half / 3) if k == 0 else (z, z * z)  # slab: ∫z dz = 0, ∫z² dz = 2h³/3
        m0 += w * a
        m1 += w * np.array([f[0], f[1], a * z1])
        m2[:2, :2] += w * s
        m2[:2, 2] += w * f * z1
        m2[2, 2] += w * a * z2
    m2[2, :2] = m2[:2, 2]
    com = m1 / m0
    c = m2 - m0 * np.outer(com, com)
    return m0, com + [origin[0], origin[1], zc], np.trace(c) * np.eye(3) - c


def prism_planes(polygon, z_bottom, z_top):
    hull = scipy.spatial.ConvexHull(polygon)
    normals = np.column_stack([hull.equations[:, :2], np.zeros(len(hull.equations))])
    offsets = -hull.equations[:, 2]
    return np.vstack([normals, [[0, 0, -1], [0, 0, 1]]]), np.concatenate([offsets, [-z_bottom, z_top]])


OFF_CENTRE_TRIANGLE = np.array([[1000.0, -500.0], [1003.0, -499.0], [1001.0, -496.5]])[::-1]  # clockwise


@pytest.mark.parametrize("polygon, z_bottom, z_top, r", [
    (OFF_CENTRE_TRIANGLE, -0.3, 0.2, 0.12),
    (OFF_CENTRE_TRIANGLE, -0.3, 0.2, 0.0),
    (np.array([[0.0, 0.0], [2.0, 0.3], [2.6, 1.4], [1.7, 2.6], [0.2, 1.9], [-0.3, 0.9]]), 0.0, 0.8, 0.3),
])
def test_extruded_polygon_matches_slice_integration(polygon, z_bottom, z_top, r):
    shape = shapes.extruded_polygon(polygon, z_bottom, z_top, r, name="cell")
    check_structure(shape)
    check_inside_q(shape, *prism_planes(polygon, z_bottom, z_top))
    volume, com, inertia = extruded_reference(polygon, z_bottom, z_top, r)
    # both exact; round-off only (relative 1e-15 of the local coordinates)
    assert shape.volume == pytest.approx(volume, rel=1e-12)
    assert shape.volume == pytest.approx(steiner_volume(shape), rel=1e-12)
    # COM far from the origin (1e3 m): float64 spacing there is 1e-13 m; 1e-10 m catches any real error
    assert np.abs(shape.com - com).max() <= 1e-10
    scale = np.abs(inertia).max()
    assert np.abs(world_inertia(shape) - inertia).max() <= 1e-11 * scale
    # the rotation diagonalises the reference tensor; body z is world z (mirror symmetry in z)
    body = shape.rotation.T @ inertia @ shape.rotation
    assert np.abs(body - np.diag(np.diag(body))).max() <= 1e-11 * scale
    assert np.abs(shape.rotation[:, 2] - [0, 0, 1]).max() <= 1e-14
    # P is the polygon inset by r (scipy half-space intersection) at z_bottom + r and z_top − r
    p = inset_polygon(polygon, r)
    world = input_vertices(shape)
    expected = np.vstack([np.column_stack([p, np.full(len(p), z)]) for z in (z_bottom + r, z_top - r)])
    assert len(world) == len(expected)
    assert np.abs(np.sort(world, axis=0) - np.sort(expected, axis=0)).max() <= 1e-10


def test_extruded_triangle_inset_is_homothety_about_incentre():
    p = OFF_CENTRE_TRIANGLE
    r = 0.12
    sides = np.linalg.norm(np.roll(p, -1, axis=0) - p, axis=1)
    (ux, uy), (vx, vy) = p[1] - p[0], p[2] - p[0]
    area = 0.5 * abs(ux * vy - uy * vx)
    rho = 2 * area / sides.sum()
    incentre = (np.roll(sides, -1)[:, None] * p).sum(axis=0) / sides.sum()  # side opposite vertex i
    shape = shapes.extruded_polygon(p, -0.3, 0.4, r)
    assert shape.inradius == pytest.approx(min(rho, 0.35), rel=1e-12)
    inner = incentre + (rho - r) / rho * (p - incentre)
    world = input_vertices(shape)[:3, :2]
    assert np.abs(np.sort(world, axis=0) - np.sort(inner, axis=0)).max() <= 1e-10  # 1e3 m coordinates


RANDOM_POLYGON = (lambda p: p[scipy.spatial.ConvexHull(p).vertices])(np.random.default_rng(5).uniform(0, 3, (30, 2)))


@pytest.mark.parametrize("polygon, exact", [
    (OFF_CENTRE_TRIANGLE, 9.5 / (np.sqrt(10) + np.sqrt(10.25) + np.sqrt(13.25))),  # 2 A / perimeter
    (np.array([[0.0, 0.0], [3.0, 0.0], [3.0, 1.0], [0.0, 1.0]]), 0.5),
    (np.array([[np.cos(a), np.sin(a)] for a in np.arange(6) * np.pi / 3]), np.cos(np.pi / 6)),
    (RANDOM_POLYGON, None),
])
def test_polygon_inradius_and_inset_up_to_collapse(polygon, exact):
    # thick cell: the 2-D inradius of the polygon is the inradius of Q
    rho = chebyshev_circle(polygon)[1] if exact is None else exact
    shape = shapes.extruded_polygon(polygon, 0.0, 10.0, 0.0)
    # exact event times vs closed forms (round-off), or vs HiGHS (its optimality tolerance ~1e-9)
    assert shape.inradius == pytest.approx(rho, rel=1e-12 if exact is not None else 1e-8)
    near = shapes.extruded_polygon(polygon, 0.0, 10.0, 0.999 * shape.inradius)
    check_structure(near)
    inner = inset_polygon(polygon, 0.999 * shape.inradius)
    assert len(near.faces) - 2 == len(inner)
    assert near.volume == pytest.approx(extruded_reference(polygon, 0.0, 10.0, 0.999 * shape.inradius)[0], rel=1e-12)
    with pytest.raises(ShapeError, match="must be < inradius"):
        shapes.extruded_polygon(polygon, 0.0, 10.0, shape.inradius * (1 + 1e-7))


def test_inset_drops_vanishing_sides_like_halfspace_intersection():
    # a hexagon with one 0.05 m side: inset by 0.2 m, that side disappears (5 side faces remain)
    polygon = np.array([[0.0, 0.0], [2.0, 0.0], [2.5, 1.0], [2.48, 1.05], [1.0, 2.0], [-0.5, 1.0]])
    shape = shapes.extruded_polygon(polygon, 0.0, 1.0, 0.2)
    check_structure(shape)
    assert len(shape.faces) == 5 + 2 and len(inset_polygon(polygon, 0.2)) == 5
    generic = shapes.convex_hull(np.vstack([np.c_[polygon, np.zeros(6)], np.c_[polygon, np.ones(6)]]), 0.2)
    # same P from two algorithms; both exact, round-off only
    assert len(generic.faces) == len(shape.faces) and len(generic.vertices) == len(shape.vertices)
    assert generic.volume == pytest.approx(shape.volume, rel=1e-12)
    assert np.abs(generic.com - shape.com).max() <= 1e-12
    assert np.abs(world_inertia(generic) - world_inertia(shape)).max() <= 1e-12 * shape.inertia_unit.max()
    assert generic.inradius == pytest.approx(shape.inradius, rel=1e-9)  # linprog vs exact event time


def test_collinear_points_and_orientation_do_not_change_the_shape():
    square = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    with_collinear = np.array([[0.0, 0.0], [0.5, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])[::-1]
    a = shapes.extruded_polygon(square, 0.0, 0.5, 0.1)
    b = shapes.extruded_polygon(with_collinear, 0.0, 0.5, 0.1)
    assert len(b.faces) == 6 and b.volume == pytest.approx(a.volume, rel=1e-14)
    assert np.abs(b.com - a.com).max() <= 1e-15 and np.abs(b.rotation - a.rotation).max() <= 1e-15


def test_regular_prism_frame_and_vertex_on_x():
    shape = shapes.regular_prism(6, 0.5, 0.4, 0.05, name="hex")
    check_structure(shape)
    assert np.abs(shape.com).max() <= 1e-15
    assert np.abs(shape.rotation - np.eye(3)).max() <= 1e-15  # Ixx = Iyy: identity choice
    top = shape.vertices[shape.vertices[:, 2] > 0]
    apothem = 0.5 * np.cos(np.pi / 6)
    on_x = (apothem - 0.05) / np.cos(np.pi / 6)  # the inset hexagon keeps its vertex directions
    assert np.abs(top - [on_x, 0.0, 0.15]).sum(axis=1).min() <= 1e-15
    assert shape.inradius == pytest.approx(0.2, rel=1e-15)
    assert shape.inertia_unit[0] == pytest.approx(shape.inertia_unit[1], rel=1e-14)


# ---------------------------------------------------------------- general hulls


RNG_POINTS = np.random.default_rng(7).normal(size=(14, 3)) * [1.0, 0.7, 0.5] + [3.0, -2.0, 1.0]


def test_zero_radius_matches_trimesh_polyhedron():
    shape = shapes.convex_hull(RNG_POINTS, 0.0)
    check_structure(shape)
    mesh = trimesh.convex.convex_hull(RNG_POINTS)
    # both exact polyhedral integrals; round-off only
    assert shape.volume == pytest.approx(mesh.volume, rel=1e-12)
    assert np.abs(shape.com - mesh.center_mass).max() <= 1e-12
    assert np.abs(world_inertia(shape) - mesh.moment_inertia).max() <= 1e-12 * shape.inertia_unit.max()
    assert len(shape.vertices) == len(mesh.vertices)


def fine_hull_reference(shape, subdivisions=(3, 4)):
    """Moments of hull(P ⊕ icosphere) at two refinements, Richardson-extrapolated (error ∝ h²)."""
    p = input_vertices(shape)
    out = []
    for sub in subdivisions:
        ico = trimesh.creation.icosphere(subdivisions=sub, radius=shape.radius)
        mesh = trimesh.convex.convex_hull((p[:, None] + ico.vertices[None]).reshape(-1, 3))
        out.append((mesh.volume, mesh.volume * mesh.center_mass, mesh.moment_inertia))
    (v3, m3, i3), (v4, m4, i4) = out
    volume = (4 * v4 - v3) / 3
    return volume, (4 * m4 - m3) / 3 / volume, (4 * i4 - i3) / 3


def test_large_radius_hull_matches_fine_polyhedral_hull():
    r = 0.4 * shapes.convex_hull(RNG_POINTS, 0.0).inradius
    shape = shapes.convex_hull(RNG_POINTS, r)
    check_structure(shape)
    hull = scipy.spatial.ConvexHull(RNG_POINTS)
    check_inside_q(shape, hull.equations[:, :3], -hull.equations[:, 3])
    assert shape.volume == pytest.approx(steiner_volume(shape), rel=1e-12)
    volume, com, inertia = fine_hull_reference(shape)
    # the icosphere reference is only accurate to ~2e-5 after extrapolation (measured); dropping
    # or mis-signing any wedge or sector term moves these by > 1e-3 here
    assert shape.volume == pytest.approx(volume, rel=1e-4)
    assert np.abs(shape.com - com).max() <= 1e-4 * shape.bounding_radius
    assert np.abs(world_inertia(shape) - inertia).max() <= 1e-4 * shape.inertia_unit.max()


def test_rigid_motion_of_the_input_moves_only_com_and_rotation():
    angle = 0.7
    axis = np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    turn = np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k
    shift = np.array([-40.0, 15.0, 3.0])
    a = shapes.convex_hull(RNG_POINTS, 0.15)
    b = shapes.convex_hull(RNG_POINTS @ turn.T + shift, 0.15)
    # exact quantities; round-off of O(50 m) coordinates only
    assert b.volume == pytest.approx(a.volume, rel=1e-12)
    assert b.inertia_unit == pytest.approx(a.inertia_unit, rel=1e-11)
    assert np.abs(b.com - (turn @ a.com + shift)).max() <= 1e-12 * 50
    assert np.abs(world_inertia(b) - turn @ world_inertia(a) @ turn.T).max() <= 1e-11 * a.inertia_unit.max()


def test_sphere_limit_is_bounded_by_two_balls():
    """Q circumscribed about a ball of radius r + ε: P is tiny and B_r ⊂ P ⊕ B_r ⊂ B_{r+b}."""
    r, eps = 0.3, 0.3e-6
    normals = np.random.default_rng(3).normal(size=(20, 3))
    normals /= np.linalg.norm(normals, axis=1)[:, None]
    centre = np.array([0.5, -0.2, 0.1])
    halfspaces = np.column_stack([normals, -(r + eps) - normals @ centre])
    q_vertices = scipy.spatial.HalfspaceIntersection(halfspaces, centre).intersections
    shape = shapes.convex_hull(q_vertices, r)
    check_structure(shape)
    assert shape.inradius == pytest.approx(r + eps, rel=1e-9)
    b = np.linalg.norm(input_vertices(shape) - centre, axis=1).max()  # P ⊂ ball(centre, b)
    assert b < 20 * eps
    ball = 4 / 3 * np.pi
    # rigorous bounds, round-off aside (1e-13 relative margin)
    assert ball * r**3 * (1 - 1e-13) <= shape.volume <= ball * (r + b) ** 3
    assert np.linalg.norm(shape.com - centre) <= b
    lower = 8 * np.pi / 15 * r**5 - shape.volume * b * b  # about the centre, less the shift to the COM
    assert (shape.inertia_unit >= lower * (1 - 1e-13)).all()
    assert (shape.inertia_unit <= 8 * np.pi / 15 * (r + b) ** 5).all()


def test_from_mesh_convex_box_equals_box():
    mesh = trimesh.creation.box(extents=(1.0, 0.6, 0.3))
    a = shapes.from_mesh(mesh.vertices, mesh.faces, 0.1, name="m")
    b = shapes.box((1.0, 0.6, 0.3), 0.1)
    assert len(a.faces) == 6 and len(a.edges) == 12
    assert a.volume == pytest.approx(b.volume, rel=1e-13)
    assert a.inertia_unit == pytest.approx(b.inertia_unit, rel=1e-13)
    assert np.abs(a.rotation - np.eye(3)).max() <= 1e-14 and np.abs(a.com).max() <= 1e-15


def test_render_mesh_is_a_closed_hull_inside_the_solid():
    shape = shapes.extruded_polygon(OFF_CENTRE_TRIANGLE, 0.0, 0.5, 0.1)
    vertices, triangles = shape.render_mesh(sphere_subdivisions=2)
    mesh = trimesh.Trimesh(vertices, triangles)
    assert mesh.is_watertight and mesh.volume > 0
    # inscribed icosphere: a little smaller than the solid (measured 0.3 % here, bound 2 %)
    assert 0.98 * shape.volume < mesh.volume < shape.volume
    assert (vertices @ shape.face_normals.T - shape.face_offsets).max() <= shape.radius * (1 + 1e-12)


def test_extruded_polygon_construction_is_fast():
    angle = np.sort(np.random.default_rng(0).uniform(0, 2 * np.pi, 7))
    polygon = 1.5 * np.column_stack([np.cos(angle), np.sin(angle)]) + [100.0, 200.0]
    best = np.inf
    for _ in range(3):  # best of three guards against a busy machine
        start = time.perf_counter()
        for _ in range(100):
            shapes.extruded_polygon(polygon, -0.4, 0.1, 0.05)
        best = min(best, (time.perf_counter() - start) / 100)
    assert best < 5e-3  # measured ~1 ms; 1e5 cells must build in minutes, not hours


# ---------------------------------------------------------------- input checks


def l_prism_mesh():
    """Concave L-shaped prism (outline with one reflex corner) extruded over z ∈ [0, 1]."""
    outline = np.array([[0, 0], [2, 0], [2, 1], [1, 1], [1, 2], [0, 2]], dtype=float)
    vertices = np.vstack([np.c_[outline, np.zeros(6)], np.c_[outline, np.ones(6)]])
    caps = [(0, 2, 1), (0, 3, 2), (0, 5, 3), (3, 5, 4)]
    faces = [f for f in caps] + [(a + 6, b + 6, c + 6) for a, c, b in caps]
    for i in range(6):
        j = (i + 1) % 6
        faces += [(i, j, j + 6), (i, j + 6, i + 6)]
    return vertices, np.array(faces)


def test_l_prism_mesh_is_closed_but_rejected_as_concave():
    vertices, faces = l_prism_mesh()
    mesh = trimesh.Trimesh(vertices, faces)
    assert mesh.is_watertight and mesh.volume == pytest.approx(3.0)  # the test mesh itself is valid
    with pytest.raises(ShapeError, match=r"shape 'L'.*not convex.*face"):
        shapes.from_mesh(vertices, faces, 0.1, name="L")


SQUARE = [(0, 0), (1, 0), (1, 1), (0, 1)]


@pytest.mark.parametrize("build, pattern", [
    (lambda: shapes.box((1, 1, 1), 0.5, name="ice_17"), r"shape 'ice_17': radius=0.5 m must be < inradius 0.5 m"),
    (lambda: shapes.box((1, 1, 1), -0.1), r"radius=-0.1 m must be >= 0"),
    (lambda: shapes.box((1, 1, 1), float("nan")), r"radius=nan must be finite"),
    (lambda: shapes.box((1, -1, 1), 0.0), r"size\[1\]=-1 m must be > 0"),
    (lambda: shapes.box((1, np.inf, 1), 0.0), r"size=.* must be 3 finite numbers"),
    (lambda: shapes.regular_prism(2, 1.0, 1.0, 0.0), r"n_sides=2 must be an integer >= 3"),
    (lambda: shapes.regular_prism(5, 1.0, 0.0, 0.0), r"height=0 m must be > 0"),
    (lambda: shapes.extruded_polygon(SQUARE, 0.0, 0.2, 0.1, name="thin"), r"'thin': radius=0.1 m must be < inradius 0.1 m"),
    (lambda: shapes.extruded_polygon(SQUARE, 0.3, 0.3, 0.0), r"z_top=0.3 m must be > z_bottom=0.3 m"),
    (lambda: shapes.extruded_polygon([(0, 0), (2, 0), (1, 0.5), (2, 2), (0, 2)], 0, 1, 0), r"not convex at vertex 2"),
    (lambda: shapes.extruded_polygon([(0, 0), (1, 0), (1, 0), (1, 1)], 0, 1, 0), r"vertex 2 repeats vertex 1"),
    (lambda: shapes.extruded_polygon([(0, 0), (2, 0), (2, 2), (2, 1)], 0, 1, 0), r"doubles back .* vertex 2"),
    (lambda: shapes.extruded_polygon([(0, 0), (1, 0), (3, 0)], 0, 1, 0), r"zero area"),
    (lambda: shapes.extruded_polygon([(0, 0), (1, np.nan), (1, 1)], 0, 1, 0), r"vertex 1 is not finite"),
    (lambda: shapes.extruded_polygon([(0, 0), (1, 1)], 0, 1, 0), r"shape \(m, 2\) with m >= 3"),
    (lambda: shapes.extruded_polygon(
        [(np.cos(a), np.sin(a)) for a in 4 * np.pi * np.arange(5) / 5], 0, 1, 0), r"self-intersecting"),
    (lambda: shapes.convex_hull([(0, 0, 0), (1, 0, 0), (0, 1, 0), (1, 1, 0), (2, 3, 0)], 0.0), r"zero volume"),
    (lambda: shapes.convex_hull([(0, 0, 0), (1, 0, 0), (0, 1, 0), (0, 0, 1)], 0.3), r"must be < inradius 0.211"),
    (lambda: shapes.from_mesh(*(lambda m: (m.vertices, m.faces[:-1]))(trimesh.creation.box()), 0.1), r"closed"),
])
def test_invalid_input_raises_shape_error_naming_field(build, pattern):
    with pytest.raises(ShapeError, match=pattern):
        build()


def test_radius_just_below_inradius_is_accepted():
    shape = shapes.box((1.0, 1.0, 1.0), 0.499)  # P is a 2 mm cube: nearly a ball
    check_structure(shape)
    volume, inertia = rounded_box_reference((1.0, 1.0, 1.0), 0.499)
    assert shape.volume == pytest.approx(volume, rel=1e-12)
    assert shape.inertia_unit == pytest.approx(inertia, rel=1e-12)

"""Dilated convex polyhedra (SPEC §2): host-side geometry and mass properties.

A shape is the Minkowski sum P ⊕ B_r of a convex base polyhedron P and a ball of radius r [m].
Every constructor takes the OUTER convex envelope Q (what the user sees, e.g. a 1 m cube) in an
INPUT frame, and r; the base polyhedron is P = Q ⊖ B_r (every face plane of Q moved inward by r),
so the dilated solid fills Q except its rounded edges and corners. 0 <= r < inradius(Q).

Mass properties are EXACT (up to float64 round-off, ~1e-15 relative): the dilated solid is split
into P, one slab per face (face × [0, r] along its normal), one cylinder wedge per edge (radius r,
opening θ_e = exterior dihedral angle) and one sphere sector per vertex (the cone of its outward
normals, solid angle Ω_v = 2π − Σ face angles at v); each piece's 0th, 1st and 2nd moments have
closed forms. Summed over vertices, the sectors' own second moments make a full ball, and their
first moments cancel pairwise along each edge, so only Ω_v is needed per vertex. The volume is
the Steiner formula V = V_P + S_P r + (r²/2) Σ_e L_e θ_e + (4/3) π r³.

Body frame: origin at the centre of mass of the dilated solid, axes along its principal axes of
inertia; x_input = rotation @ x_body + com. The rotation is deterministic and proper: principal
axes are matched to the input axes they are closest to (a box or an extruded cell keeps its axes,
body z = input z for an extruded polygon), with non-negative diagonal. Where principal moments
coincide to 1e-9 relative (cube, regular prism, regular hexagonal cell), the body axes inside the
degenerate subspace are the projections of the input axes (identity for all three equal); the
inertia tensor is then diagonal in body axes to within that 1e-9.

Geometric tolerance tol = 1e-9 × the size of Q: r must be below inradius − tol (P keeps a volume);
polygon vertices closer than tol are rejected as repeats; sides of the 2-D inset that would vanish
within tol of r are dropped; hull planes that coincide to tol are merged.
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np
import scipy.optimize
import scipy.sparse
import scipy.sparse.csgraph
import scipy.spatial
import trimesh

_REL_TOL = 1e-9  # geometric tolerance, relative to the size of Q
_SIN_TOL = 1e-9  # |sin| of a turn below which polygon vertices count as collinear


class ShapeError(ValueError):
    """Invalid shape input; the message names the shape, the field and the allowed range."""


@dataclass(frozen=True, eq=False)
class ConvexShape:
    """A dilated convex polyhedron P ⊕ B_r. Arrays are read-only; geometry is in the BODY frame.

    faces: polygons of P, vertex indices counter-clockwise seen from outside, coplanar triangles
    merged. face_normals/face_offsets: outward unit normals n and offsets d with n·x = d on the
    face plane of P. edges: each edge of P once; edge_faces: its two adjacent faces.
    volume [m^3], inertia_unit [m^5] (principal moments per unit density about the COM, body axes),
    bounding_radius [m] (sphere about the COM holding the dilated solid), inradius [m] of Q,
    com [m] (input frame), rotation (x_input = rotation @ x_body + com, det +1).
    """

    name: str
    radius: float
    vertices: np.ndarray
    faces: tuple
    face_normals: np.ndarray
    face_offsets: np.ndarray
    edges: np.ndarray
    edge_faces: np.ndarray
    volume: float
    inertia_unit: np.ndarray
    bounding_radius: float
    inradius: float
    com: np.ndarray
    rotation: np.ndarray

    def render_mesh(self, sphere_subdivisions=1):
        """Triangle mesh of the dilated solid in the body frame, for visualisation only.

        Convex hull of P's vertices ⊕ the vertices of an icosphere of radius r (inscribed in the
        ball, so the mesh lies slightly inside the true surface). Returns (vertices (n,3) float64,
        triangles (m,3) int64), triangles counter-clockwise seen from outside.
        """
        points = self.vertices
        if self.radius > 0.0:
            sphere = trimesh.creation.icosphere(subdivisions=sphere_subdivisions, radius=self.radius)
            points = (points[:, None, :] + sphere.vertices[None, :, :]).reshape(-1, 3)
        hull = trimesh.convex.convex_hull(points)
        return np.asarray(hull.vertices, dtype=np.float64), np.asarray(hull.faces, dtype=np.int64)


# ---------------------------------------------------------------- constructors


def box(size, radius, name="box"):
    """Q = axis-aligned box of edge lengths size = (lx, ly, lz) [m], centred on the origin."""
    size = _vector(name, "size", size, 3)
    for axis, length in enumerate(size):
        if not length > 0.0:
            raise ShapeError(f"shape {name!r}: size[{axis}]={length:g} m must be > 0")
    hx, hy = size[0] / 2, size[1] / 2
    rectangle = [(-hx, -hy), (hx, -hy), (hx, hy), (-hx, hy)]
    return extruded_polygon(rectangle, -size[2] / 2, size[2] / 2, radius, name=name)


def regular_prism(n_sides, circumradius, height, radius, name="regular_prism"):
    """Q = regular n-gon of circumradius [m] in xy, a vertex on +x, extruded over z ∈ ±height/2."""
    if not (isinstance(n_sides, (int, np.integer)) and not isinstance(n_sides, bool) and n_sides >= 3):
        raise ShapeError(f"shape {name!r}: n_sides={n_sides!r} must be an integer >= 3")
    circumradius = _scalar(name, "circumradius", circumradius)
    height = _scalar(name, "height", height)
    for field, value in (("circumradius", circumradius), ("height", height)):
        if not value > 0.0:
            raise ShapeError(f"shape {name!r}: {field}={value:g} m must be > 0")
    angle = 2.0 * np.pi * np.arange(n_sides) / n_sides
    polygon = circumradius * np.column_stack([np.cos(angle), np.sin(angle)])
    return extruded_polygon(polygon, -height / 2, height / 2, radius, name=name)


def extruded_polygon(polygon, z_bottom, z_top, radius, name="extruded_polygon"):
    """Q = convex polygon (m,2) [m] in the xy plane of the WORLD frame, extruded over [z_bottom, z_top].

    Either orientation is accepted; collinear points are dropped; repeated, non-convex,
    self-intersecting or back-tracking vertices raise ShapeError naming the vertex index. `com`
    and `rotation` of the result place the body in the world. P is built directly: the polygon
    inset by r (edges that vanish in the inset are removed) extruded over [z_bottom + r, z_top − r].
    """
    r = _radius(name, radius)
    z_bottom = _scalar(name, "z_bottom", z_bottom)
    z_top = _scalar(name, "z_top", z_top)
    if not z_top > z_bottom:
        raise ShapeError(f"shape {name!r}: z_top={z_top:g} m must be > z_bottom={z_bottom:g} m")
    poly = np.array(polygon, dtype=np.float64)
    if poly.ndim != 2 or poly.shape[1] != 2 or poly.shape[0] < 3:
        raise ShapeError(f"shape {name!r}: polygon must have shape (m, 2) with m >= 3, got {poly.shape}")
    bad = np.nonzero(~np.isfinite(poly).all(axis=1))[0]
    if bad.size:
        raise ShapeError(f"shape {name!r}: polygon vertex {bad[0]} is not finite: {poly[bad[0]]}")
    centre = poly.mean(axis=0)
    poly -= centre
    half = (z_top - z_bottom) / 2
    tol = _REL_TOL * math.hypot(np.abs(poly).max(), half)
    normals, offsets = _polygon_lines(name, poly, tol)
    inradius_2d, lines = _inset_lines(normals, offsets, r, tol)
    inradius = min(inradius_2d, half)
    _check_radius_below(name, r, inradius, tol)
    normals = normals[lines]
    corners = _corners(normals, offsets[lines] - r)  # corner j joins side j to side j+1
    k = len(lines)
    zeros = np.zeros((k, 1))
    vertices = np.vstack([np.hstack([corners, zeros - (half - r)]), np.hstack([corners, zeros + (half - r)])])
    j = np.arange(k)
    sides = np.column_stack([(j - 1) % k, j, k + j, k + (j - 1) % k])
    faces = [*sides, j[::-1], k + j]
    face_normals = np.vstack([np.hstack([normals, zeros]), [[0.0, 0.0, -1.0], [0.0, 0.0, 1.0]]])
    origin = np.array([centre[0], centre[1], (z_top + z_bottom) / 2])
    return _assemble(name, r, inradius, vertices, faces, face_normals, origin)


def convex_hull(points, radius, name="convex_hull"):
    """Q = convex hull of points (n,3) [m] in the input frame."""
    r = _radius(name, radius)
    points = np.array(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or points.shape[0] < 4:
        raise ShapeError(f"shape {name!r}: points must have shape (n, 3) with n >= 4, got {points.shape}")
    bad = np.nonzero(~np.isfinite(points).all(axis=1))[0]
    if bad.size:
        raise ShapeError(f"shape {name!r}: point {bad[0]} is not finite: {points[bad[0]]}")
    origin = points.mean(axis=0)
    points -= origin
    size = np.linalg.norm(points, axis=1).max()
    tol = _REL_TOL * size
    try:
        hull = scipy.spatial.ConvexHull(points)
    except scipy.spatial.QhullError:
        hull = None
    if size == 0.0 or hull is None or hull.volume <= tol * size * size:
        raise ShapeError(f"shape {name!r}: points are degenerate (coplanar or fewer): Q has zero volume")
    plane_normals, plane_offsets = _unique_planes(hull.equations[:, :3], -hull.equations[:, 3], tol)
    vertices, faces, face_normals, inradius = _halfspace_polytope(name, plane_normals, plane_offsets, r, tol)
    return _assemble(name, r, inradius, vertices, faces, face_normals, origin)


def from_mesh(vertices, faces, radius, name="mesh"):
    """Q = the solid bounded by a closed CONVEX triangle mesh (vertices (n,3) [m], faces (m,3)).

    Rejects open, inconsistently wound or non-convex meshes (a vertex more than 1e-9 × size
    outside a face plane).
    """
    r = _radius(name, radius)
    vertices = np.array(vertices, dtype=np.float64)
    faces = np.array(faces)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or not np.isfinite(vertices).all():
        raise ShapeError(f"shape {name!r}: vertices must be finite with shape (n, 3)")
    if faces.ndim != 2 or faces.shape[1] != 3 or faces.dtype.kind not in "iu" or faces.size == 0:
        raise ShapeError(f"shape {name!r}: faces must be integer triangles with shape (m, 3)")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise ShapeError(f"shape {name!r}: faces index vertices outside 0..{len(vertices) - 1}")
    mesh = trimesh.Trimesh(vertices, faces, process=True, validate=False)
    if not (mesh.is_watertight and mesh.is_winding_consistent):
        raise ShapeError(f"shape {name!r}: mesh must be closed (watertight) and consistently wound")
    if mesh.volume < 0.0:
        mesh.invert()
    size = np.ptp(mesh.vertices, axis=0).max()
    tol = _REL_TOL * size
    for start in range(0, len(mesh.faces), 1024):  # chunks bound the (n_vertices, 1024) distance matrix
        normals = mesh.face_normals[start:start + 1024]
        offsets = np.einsum("ij,ij->i", normals, mesh.triangles[start:start + 1024, 0])
        outside = mesh.vertices @ normals.T - offsets
        if outside.max() > tol:
            vertex, face = np.unravel_index(np.argmax(outside), outside.shape)
            raise ShapeError(
                f"shape {name!r}: mesh is not convex: a vertex at {mesh.vertices[vertex]} lies "
                f"{outside[vertex, face]:.3g} m outside the plane of face {start + face} (allowed {tol:.3g} m)"
            )
    return convex_hull(mesh.vertices, r, name=name)


# ---------------------------------------------------------------- input checks


def _scalar(name, field, value):
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise ShapeError(f"shape {name!r}: {field}={value!r} must be a real number") from None
    if not math.isfinite(value):
        raise ShapeError(f"shape {name!r}: {field}={value} must be finite")
    return value


def _vector(name, field, value, n):
    value = np.array(value, dtype=np.float64)
    if value.shape != (n,) or not np.isfinite(value).all():
        raise ShapeError(f"shape {name!r}: {field}={value!r} must be {n} finite numbers")
    return value


def _radius(name, radius):
    r = _scalar(name, "radius", radius)
    if r < 0.0:
        raise ShapeError(f"shape {name!r}: radius={r:g} m must be >= 0 (0 <= r < inradius)")
    return r


def _check_radius_below(name, r, inradius, tol):
    if not r < inradius - tol:
        raise ShapeError(
            f"shape {name!r}: radius={r:g} m must be < inradius {inradius:g} m of the outer shape Q "
            f"(0 <= r < inradius, with a margin of {tol:.2g} m so that P keeps a volume)"
        )


# ---------------------------------------------------------------- 2-D polygon (extruded cells)


def _polygon_lines(name, poly, tol):
    """Validate a convex polygon (m,2); return its CCW side lines: unit outward normals, offsets."""
    m = len(poly)
    step = np.roll(poly, -1, axis=0) - poly  # side i runs from vertex i to vertex i+1
    repeated = np.nonzero(np.hypot(step[:, 0], step[:, 1]) <= tol)[0]
    if repeated.size:
        i = repeated[0]
        raise ShapeError(f"shape {name!r}: polygon vertex {(i + 1) % m} repeats vertex {i} (distance <= {tol:.2g} m)")
    twice_area = np.sum(poly[:, 0] * step[:, 1] - poly[:, 1] * step[:, 0])
    if abs(twice_area) <= tol * np.abs(poly).max():
        raise ShapeError(f"shape {name!r}: polygon has zero area (all vertices collinear)")
    index = np.arange(m) if twice_area > 0 else np.arange(m)[::-1]  # counter-clockwise order
    q = poly[index]
    out = np.roll(q, -1, axis=0) - q
    into = np.roll(out, 1, axis=0)
    norms = np.hypot(out[:, 0], out[:, 1]) * np.hypot(into[:, 0], into[:, 1])
    sin = (into[:, 0] * out[:, 1] - into[:, 1] * out[:, 0]) / norms
    cos = np.einsum("ij,ij->i", into, out) / norms
    straight = np.abs(sin) <= _SIN_TOL
    back = np.nonzero(straight & (cos < 0.0))[0]
    if back.size:
        raise ShapeError(f"shape {name!r}: polygon doubles back on itself at vertex {index[back[0]]} (collinear spike)")
    reflex = np.nonzero(sin < -_SIN_TOL)[0]
    if reflex.size:
        raise ShapeError(f"shape {name!r}: polygon is not convex at vertex {index[reflex[0]]} (reflex turn)")
    turning = np.cumsum(np.where(straight, 0.0, np.arctan2(sin, cos)))
    if turning[-1] > 2.0 * np.pi + 1e-6:
        i = index[np.argmax(turning > 2.0 * np.pi + 1e-6)]
        raise ShapeError(f"shape {name!r}: polygon is self-intersecting: its boundary has wound once around by vertex {i}")
    q = q[~straight]
    side = np.roll(q, -1, axis=0) - q
    normals = np.column_stack([side[:, 1], -side[:, 0]]) / np.hypot(side[:, 0], side[:, 1])[:, None]
    return normals, np.einsum("ij,ij->i", normals, q)


def _corners(normals, offsets):
    """Intersections of consecutive lines n·x = c: corner j joins line j and line j+1."""
    k = np.arange(1, len(normals) + 1) % len(normals)
    n1, c1 = normals[k], offsets[k]
    det = normals[:, 0] * n1[:, 1] - normals[:, 1] * n1[:, 0]
    return np.column_stack([offsets * n1[:, 1] - c1 * normals[:, 1], normals[:, 0] * c1 - n1[:, 0] * offsets]) / det[:, None]


def _inset_lines(normals, offsets, r, tol):
    """Shrink a convex polygon (CCW lines n·x <= c) by moving every line inward at unit speed.

    Each side j shortens at the rate tan(β_a/2) + tan(β_b/2) (β the turns at its ends) and is
    removed when it vanishes; the polygon collapses when removing a side would leave a turn >= π.
    Returns (inradius, indices of the lines that bound the polygon inset by r); a side that would
    vanish within tol after r is removed too.
    """
    alive = np.arange(len(normals))
    t, at_r = 0.0, None
    while True:
        k = len(alive)
        n, c = normals[alive], offsets[alive] - t
        corner = _corners(n, c)
        following, preceding = np.arange(1, k + 1) % k, np.arange(-1, k - 1) % k
        n1 = n[following]
        turn = np.arctan2(n[:, 0] * n1[:, 1] - n[:, 1] * n1[:, 0], np.einsum("ij,ij->i", n, n1))
        half_tan = np.tan(turn / 2)
        side = corner - corner[preceding]  # side j runs from corner j-1 to corner j
        vanish = t + np.hypot(side[:, 0], side[:, 1]) / (half_tan + half_tan[preceding])
        j = int(np.argmin(vanish))
        if at_r is None and vanish[j] > r + tol:
            at_r = alive
        if k == 3:
            return vanish[j], at_r
        a, b = n[preceding[j]], n[following[j]]
        merged = math.atan2(a[0] * b[1] - a[1] * b[0], a[0] * b[0] + a[1] * b[1])
        if merged <= 0.0 or merged >= np.pi - _SIN_TOL:
            return vanish[j], at_r
        alive = alive[np.arange(k) != j]
        t = vanish[j]


# ---------------------------------------------------------------- 3-D half-space polytope (hulls, meshes)


def _unique_planes(normals, offsets, tol):
    """Merge planes n·x = d that coincide to tol (qhull reports one plane per triangle).

    Clusters are the connected components of the graph linking planes closer than tol, so
    near-coplanar chains merge into one plane (the first of the cluster).
    """
    plane = np.column_stack([normals, offsets * (_REL_TOL / tol)])
    pairs = scipy.spatial.cKDTree(plane).query_pairs(_REL_TOL, output_type="ndarray")
    graph = scipy.sparse.coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(plane),) * 2)
    label = scipy.sparse.csgraph.connected_components(graph, directed=False)[1]
    keep = np.unique(label, return_index=True)[1]
    return normals[keep], offsets[keep]


def _halfspace_polytope(name, normals, offsets, r, tol):
    """P = {x : n_i·x <= d_i − r}: (vertices, CCW faces, face normals, inradius of Q)."""
    lp = scipy.optimize.linprog(
        c=[0.0, 0.0, 0.0, -1.0],
        A_ub=np.column_stack([normals, np.ones(len(normals))]),
        b_ub=offsets,
        bounds=[(None, None)] * 3 + [(0.0, None)],
        method="highs",
    )
    if lp.status != 0 or lp.x[3] <= tol:
        raise ShapeError(f"shape {name!r}: Q is degenerate (zero volume or unbounded)")
    centre, inradius = lp.x[:3], lp.x[3]
    _check_radius_below(name, r, inradius, tol)
    try:
        polytope = scipy.spatial.HalfspaceIntersection(np.column_stack([normals, r - offsets]), centre)
    except scipy.spatial.QhullError:
        raise ShapeError(f"shape {name!r}: P = Q ⊖ B_r is numerically degenerate for radius={r:g} m") from None
    # qhull's dual facets give the combinatorics: vertex v of P lies on the planes dual_facets[v]
    vertices = polytope.intersections
    vertex = np.concatenate([np.full(len(f), v) for v, f in enumerate(polytope.dual_facets)])
    plane = np.concatenate(polytope.dual_facets)
    faces, face_normals = [], []
    for i in np.unique(plane):
        on = vertex[plane == i]
        if len(on) < 3:
            continue  # the plane touches P along an edge or at a vertex only
        rel = vertices[on] - vertices[on].mean(axis=0)
        u = rel[np.argmax(np.linalg.norm(rel, axis=1))]
        v = np.cross(normals[i], u)
        faces.append(on[np.argsort(np.arctan2(rel @ v, rel @ u))])
        face_normals.append(normals[i])
    return vertices, faces, np.array(face_normals), inradius


# ---------------------------------------------------------------- mass properties and body frame


def _face_corners(faces):
    """Flattened face corners: (vertex, previous vertex, next vertex, face index, position in face)."""
    size = np.array([len(f) for f in faces])
    here = np.concatenate(faces)
    start = np.repeat(np.cumsum(size) - size, size)
    pos = np.arange(len(here)) - start
    length = np.repeat(size, size)
    face = np.repeat(np.arange(len(faces)), size)
    return here, here[start + (pos - 1) % length], here[start + (pos + 1) % length], face, pos


def _edges(name, here, nxt, face, n_vertices):
    """Edges (E,2) of a closed polyhedron from its face corners, and the two faces (E,2) of each."""
    key = np.minimum(here, nxt).astype(np.int64) * n_vertices + np.maximum(here, nxt)
    order = np.argsort(key, kind="stable")
    key = key[order]
    if len(key) % 2 or (key[0::2] != key[1::2]).any() or (key[2::2] == key[1:-1:2]).any():
        raise ShapeError(f"shape {name!r}: P is numerically degenerate (an edge is not shared by exactly two faces)")
    edges = np.column_stack([key[0::2] // n_vertices, key[0::2] % n_vertices]).astype(np.int32)
    return edges, face[order].reshape(-1, 2).astype(np.int32)


def _moments(vertices, corners, normals, edges, edge_faces, r):
    """0th, 1st, 2nd moments (∫dV, ∫x dV, ∫x xᵀ dV) of P ⊕ B_r about the frame origin (exact)."""
    here, prev, nxt, face, pos = corners
    fan = np.nonzero((pos > 0) & (nxt != here[pos == 0][face]))[0]  # triangles (first, corner, next)
    tri = np.column_stack([here[pos == 0][face[fan]], here[fan], nxt[fan]])
    tri_normal = normals[face[fan]]
    p0, p1, p2 = vertices[tri[:, 0]], vertices[tri[:, 1]], vertices[tri[:, 2]]
    s = p0 + p1 + p2
    outer = np.einsum("ti,tj->tij", p0, p0) + np.einsum("ti,tj->tij", p1, p1)
    outer += np.einsum("ti,tj->tij", p2, p2) + np.einsum("ti,tj->tij", s, s)
    # P: tetrahedra (origin, p0, p1, p2)
    six_vol = np.einsum("ti,ti->t", p0, np.cross(p1, p2))
    m0 = six_vol.sum() / 6
    m1 = six_vol @ s / 24
    m2 = np.einsum("t,tij->ij", six_vol / 120, outer)
    # face slabs: face triangle × [0, r] along its normal
    area = 0.5 * np.einsum("ti,ti->t", np.cross(p1 - p0, p2 - p0), tri_normal)
    first = area[:, None] * s / 3
    first_n = first.T @ tri_normal
    m0 += r * area.sum()
    m1 += r * first.sum(axis=0)  # the (r²/2) Σ A n term vanishes on a closed surface
    m2 += r * np.einsum("t,tij->ij", area / 12, outer) + r * r / 2 * (first_n + first_n.T)
    m2 += r**3 / 3 * np.einsum("t,ti,tj->ij", area, tri_normal, tri_normal)
    # edge wedges: a + t ê + ρ (cos φ n1 + sin φ w), t ∈ [0, L], ρ ∈ [0, r], φ ∈ [0, θ]
    a, b = vertices[edges[:, 0]], vertices[edges[:, 1]]
    e = b - a
    length = np.linalg.norm(e, axis=1)
    e_hat = e / length[:, None]
    n1, n2 = normals[edge_faces[:, 0]], normals[edge_faces[:, 1]]
    theta = np.arctan2(np.linalg.norm(np.cross(n1, n2), axis=1), np.einsum("ij,ij->i", n1, n2))
    w = np.cross(e_hat, n1)
    w *= np.where(np.einsum("ij,ij->i", w, n2) < 0.0, -1.0, 1.0)[:, None]
    sin, cos = np.sin(theta), np.cos(theta)
    u1 = n1 * sin[:, None] + w * (1.0 - cos)[:, None]  # ∫ u dφ
    u2 = (  # ∫ u uᵀ dφ
        np.einsum("t,ti,tj->tij", theta / 2 + sin * cos / 2, n1, n1)
        + np.einsum("t,ti,tj->tij", theta / 2 - sin * cos / 2, w, w)
        + np.einsum("t,ti,tj->tij", sin * sin / 2, n1, w)
        + np.einsum("t,ti,tj->tij", sin * sin / 2, w, n1)
    )
    mid = (a + b) / 2
    line2 = np.einsum("ti,tj->tij", a, a) + (np.einsum("ti,tj->tij", a, e) + np.einsum("ti,tj->tij", e, a)) / 2
    line2 += np.einsum("ti,tj->tij", e, e) / 3  # (1/L) ∫ p pᵀ dt along the edge
    section = theta * r * r / 2 * length
    lu1 = np.einsum("t,ti,tj->ij", length, mid, u1)
    m0 += section.sum()
    m1 += section @ mid + r**3 / 3 * (length @ u1)
    m2 += np.einsum("t,tij->ij", section, line2) + r**3 / 3 * (lu1 + lu1.T)
    m2 += r**4 / 4 * np.einsum("t,tij->ij", length, u2)
    # vertex sectors: the cone of outward normals at v (solid angle Ω_v = 2π − Σ face angles at v)
    # has, about v, ∫dV = Ω_v r³/3, ∫x dV = (r⁴/8) Σ_{edges at v} θ_e unit(v − other end) and
    # ∫x xᵀ dV = (r⁵/5) ∫_Ω u uᵀ dω. Summed over v, the first moments cancel edge by edge, their
    # cross terms with v give (r⁴/4) Σ_e θ_e L_e ê êᵀ, and the second moments make a full ball.
    to_prev, to_next = vertices[prev] - vertices[here], vertices[nxt] - vertices[here]
    angle = np.arctan2(np.linalg.norm(np.cross(to_prev, to_next), axis=1), np.einsum("ij,ij->i", to_prev, to_next))
    omega = 2.0 * np.pi - np.bincount(here, angle, minlength=len(vertices))
    m0 += 4.0 * np.pi / 3 * r**3
    m1 += r**3 / 3 * (omega @ vertices)
    m2 += r**3 / 3 * np.einsum("v,vi,vj->ij", omega, vertices, vertices)
    m2 += r**4 / 4 * np.einsum("t,ti,tj->ij", theta * length, e_hat, e_hat)
    m2 += 4.0 * np.pi / 15 * r**5 * np.eye(3)
    return m0, m1, m2


def _principal_frame(inertia):
    """Proper rotation R (columns: principal axes in the input frame) chosen as described above."""
    moments, vectors = np.linalg.eigh(inertia)
    tol = _REL_TOL * np.abs(moments).max()
    equal_low, equal_high = moments[1] - moments[0] <= tol, moments[2] - moments[1] <= tol
    if equal_low and equal_high:
        return np.eye(3)
    rotation = np.zeros((3, 3))
    if equal_low or equal_high:
        single = 2 if equal_low else 0
        axis = vectors[:, single]
        k = int(np.argmax(np.abs(axis)))
        plane = np.delete(vectors, single, axis=1)
        i, j = (k + 1) % 3, (k + 2) % 3
        rotation[:, k] = axis * np.sign(axis[k])
        rotation[:, i] = plane @ plane[i]  # projection of input axis i onto the degenerate plane
        rotation[:, i] /= np.linalg.norm(rotation[:, i])
        rotation[:, j] = np.cross(rotation[:, k], rotation[:, i])
        return rotation
    perm = max(itertools.permutations(range(3)), key=lambda p: sum(abs(vectors[axis, p[axis]]) for axis in range(3)))
    rotation = vectors[:, perm]
    rotation[:, :2] *= np.where(np.diag(rotation)[:2] < 0.0, -1.0, 1.0)
    rotation[:, 2] = np.cross(rotation[:, 0], rotation[:, 1])
    return rotation


def _assemble(name, r, inradius, vertices, faces, normals, origin):
    """Mass properties and body frame of P (given relative to `origin` of the input frame)."""
    faces = [np.asarray(f, dtype=np.int32) for f in faces]
    corners = _face_corners(faces)
    edges, edge_faces = _edges(name, corners[0], corners[2], corners[3], len(vertices))
    if not (np.linalg.norm(vertices[edges[:, 1]] - vertices[edges[:, 0]], axis=1) > 0.0).all():
        raise ShapeError(f"shape {name!r}: P is numerically degenerate (an edge of zero length)")
    volume, first, second = _moments(vertices, corners, normals, edges, edge_faces, r)
    centre = first / volume
    about_com = second - volume * np.outer(centre, centre)
    rotation = _principal_frame(np.trace(about_com) * np.eye(3) - about_com)
    body = (vertices - centre) @ rotation
    body_normals = normals @ rotation
    here, _, _, face, _ = corners
    offsets = np.bincount(face, np.einsum("ij,ij->i", body_normals[face], body[here])) / np.bincount(face)
    second_body = rotation.T @ about_com @ rotation
    inertia = np.trace(second_body) - np.diag(second_body)
    com = origin + centre
    for array in (body, body_normals, offsets, edges, edge_faces, inertia, com, rotation, *faces):
        array.setflags(write=False)
    return ConvexShape(
        name=name,
        radius=r,
        vertices=body,
        faces=tuple(faces),
        face_normals=body_normals,
        face_offsets=offsets,
        edges=edges,
        edge_faces=edge_faces,
        volume=float(volume),
        inertia_unit=inertia,
        bounding_radius=float(np.linalg.norm(body, axis=1).max() + r),
        inradius=float(inradius),
        com=com,
        rotation=rotation,
    )

"""Contact detection against a float64 brute-force reference (SPEC §3).

Scene: 10,000 pairs of random convex dilated polyhedra, each pair its own island (pair centres on
a lattice 5 m apart; bounding radii are < 0.65 m). The shapes come from a pool of 40 convex hulls
of 6-14 random points (size ~1 m, r = 2-15 % of the inradius of Q). A has a random orientation;
a direction n and a support feature of each base polyhedron in ±n are chosen, and B is placed so
that its support point sits at A's support point + s n, with s ∈ [-0.5, 1.5] × (r_A + r_B).
Because both points are extreme along n, the base polyhedra are then exactly s apart for s > 0
(the support planes separate them and the two points realise that gap), and overlap by at most
|s| along n for s < 0. The kinds of closest features are mixed on purpose (fractions in KINDS):
vertex-vertex (random n), vertex-face and face-vertex (n a face normal of one body, the other's
support vertex), edge-edge (n inside both edges' normal cones, B twisted at random about n),
and the degenerate parallel cases face-face and edge-over-face (the hard cases of SPEC §3).
With a plain support-extent placement along a random u the true gap is mostly far above s (the
support points are offset sideways), so almost no pair would sit near contact.

The kernel runs once (nothing moves) with diagnostics on; per pair we read the sub-contact count,
the largest overlap δ and its normal.

Reference (numpy float64, no Voronoi-region logic, nothing shared with the kernel but the shapes'
vertex lists and face polygons): the distance between the boundaries of the two base polyhedra
is the minimum over
- vertex of one vs face polygon of the other: full point-polygon distance = the plane distance
  where the point projects inside one of the polygon's fan triangles, else the distance to the
  polygon's boundary, which is the vertex-edge term below;
- vertex of one vs edge of the other (clamped point-segment);
- edge vs edge (clamped segment-segment, Ericson's algorithm, parallel edges included);
with the closest points kept. Intersection test: two disjoint convex sets are separated by the
plane normal to their closest-point segment, so the pair is separated iff every vertex of A is
on A's side of that plane and every vertex of B on B's side; otherwise the base polyhedra
intersect and d = 0 (their boundaries cross, so the boundary distance is ~0 and its direction
meaningless). Speed-up, exact: with B inside the half-space n·x >= c_B = min_B n·v, a feature of A
whose n-projection stays below c_B − D is farther than D from B (likewise for B), so for any
upper bound D of d those features cannot be closest. We take D = |s| + 2 cm (the construction's
two points are |s| apart), which still leaves the search several features deep.
"""
from __future__ import annotations

import math
import time

import numpy as np
import pytest
import warp as wp
from scipy.spatial.transform import Rotation

from dpdem_warp import shapes
from dpdem_warp.builder import ModelBuilder
from dpdem_warp.kernels import contact as kc
from dpdem_warp.materials import Material
from dpdem_warp.simulator import SimulationError, Simulator

DEVICES = ["cpu"] + (["cuda:0"] if wp.get_cuda_device_count() > 0 else [])

N_PAIRS = 10_000
N_SHAPES = 40
# [m] lattice spacing of the pairs: |x_B - x_A| < 1.3 m, so bodies of different pairs are > 2.4 m
# apart, beyond two bounding radii (< 0.65 m each) plus the skin (~0.13 m)
SPACING = 5.0
D_EXTRA = 0.02  # [m] search depth of the reference beyond the known upper bound |s| of d
SEED = 20250611
KINDS = {"vertex-vertex": 0.10, "vertex-face": 0.20, "face-vertex": 0.20, "edge-edge": 0.25,
         "face-face": 0.10, "edge-face": 0.15}

# Tolerances (measured on CPU, seed above: overlap error <= 7e-16 m, normal error <= 3e-11 rad,
# smallest |δ| of any pair 2e-6 m).
# Classification band: float64 round-off of the pair geometry is ~1e-14 m (COMs up to 110 m from
# the origin), and the kernel's face-prism tolerance 1e-9 × bound only swaps which of two equal
# distances is reported (error ε²/2s for a point ε outside the prism); 1e-10 m is 10^4 × that
# round-off, while a missed or spurious feature shows up at the 1e-6..1e-2 m scale of δ.
BAND = 1.0e-10  # [m]
# Overlap of separated pairs: same round-off argument (1000 × 1e-14 m); a wrong closest feature,
# e.g. a face-plane distance used for a vertex outside that face's prism, errs by 1e-6..1e-2 m.
TOL_DEPTH = 1.0e-11  # [m]
# Normal of the deepest sub-contact: the closest-point direction is exact to ~1e-16 m / d with
# d >= 6e-7 m here (~2e-10 rad); the wrong feature's normal (a face normal instead of an edge-edge
# direction) is off by degrees.
TOL_ANGLE = 1.0e-8  # [rad]


# ----------------------------------------------------------------------------- random geometry


def random_pool(rng, n_shapes=N_SHAPES, points=(6, 15)) -> list:
    """Convex hulls of 6-14 (`points`) random points on a jittered ellipsoid of semi-axes ~0.5 m;
    r = 2-15 % of the inradius of Q (built once without dilation to learn the inradius)."""
    pool = []
    for k in range(n_shapes):
        n = int(rng.integers(*points))
        p = rng.normal(size=(n, 3))
        p /= np.linalg.norm(p, axis=1)[:, None]
        p *= rng.uniform(0.6, 1.0, size=(n, 1)) * 0.5 * rng.uniform(0.7, 1.3, size=3)
        inradius = shapes.convex_hull(p, 0.0).inradius
        pool.append(shapes.convex_hull(p, rng.uniform(0.02, 0.15) * inradius, name=f"hull{k}"))
    return pool


def _unit(v):
    return v / np.linalg.norm(v)


def _rotation_taking(a, b) -> np.ndarray:
    """Matrix of the minimal rotation taking unit vector a to unit vector b."""
    return Rotation.align_vectors(np.atleast_2d(b), np.atleast_2d(a))[0].as_matrix()


def _twist(n, angle) -> np.ndarray:
    return Rotation.from_rotvec(angle * n).as_matrix()


def _in_face(rng, s, f) -> np.ndarray:
    """A random interior point of face f of shape s (body frame): Dirichlet weights of its corners."""
    corners = np.asarray(s.vertices)[np.asarray(s.faces[f])]
    return rng.dirichlet(np.ones(len(corners))) @ corners


def _on_edge(rng, s, e):
    a, b = np.asarray(s.vertices)[s.edges[e]]
    return a + rng.uniform(0.1, 0.9) * (b - a)


def _edge_cone(rng, s, e):
    """A unit direction strictly inside the normal cone of edge e (body frame)."""
    n1, n2 = np.asarray(s.face_normals)[s.edge_faces[e]]
    lam = rng.uniform(0.1, 0.9)
    return _unit((1 - lam) * n1 + lam * n2)


def _support(s, R, n):
    """Body-frame vertex of shape s (orientation R) extreme along world direction n."""
    v = np.asarray(s.vertices)
    return v[np.argmax(v @ R.T @ n)]


def place_pair(kind, A, B, rng):
    """Orientations R_A, R_B, the unit direction n (A -> B), the support point p_A of A (world,
    relative to x_A) and the support point p_B of B (B's body frame)."""
    R_A = Rotation.random(random_state=rng).as_matrix()
    twist = rng.uniform(0.0, 2.0 * np.pi)
    if kind == "vertex-vertex":
        n = _unit(rng.normal(size=3))
        R_B = Rotation.random(random_state=rng).as_matrix()
        p_a, p_b = R_A @ _support(A, R_A, n), _support(B, R_B, -n)
    elif kind == "vertex-face":
        f = rng.integers(len(A.faces))
        n = R_A @ A.face_normals[f]
        R_B = Rotation.random(random_state=rng).as_matrix()
        p_a, p_b = R_A @ _in_face(rng, A, f), _support(B, R_B, -n)
    elif kind == "face-vertex":
        g = rng.integers(len(B.faces))
        R_B = Rotation.random(random_state=rng).as_matrix()
        n = -(R_B @ B.face_normals[g])
        p_a, p_b = R_A @ _support(A, R_A, n), _in_face(rng, B, g)
    elif kind == "edge-edge":
        e = rng.integers(len(A.edges))
        n = R_A @ _edge_cone(rng, A, e)
        eb = rng.integers(len(B.edges))
        R_B = _twist(n, twist) @ _rotation_taking(_edge_cone(rng, B, eb), -n)
        p_a, p_b = R_A @ _on_edge(rng, A, e), _on_edge(rng, B, eb)
    elif kind == "face-face":
        f, g = rng.integers(len(A.faces)), rng.integers(len(B.faces))
        n = R_A @ A.face_normals[f]
        R_B = _twist(n, twist) @ _rotation_taking(B.face_normals[g], -n)
        p_a, p_b = R_A @ _in_face(rng, A, f), _in_face(rng, B, g)
    elif kind == "edge-face":
        f, eb = rng.integers(len(A.faces)), rng.integers(len(B.edges))
        n = R_A @ A.face_normals[f]
        R_B = _twist(n, twist) @ _rotation_taking(_edge_cone(rng, B, eb), -n)
        p_a, p_b = R_A @ _in_face(rng, A, f), _on_edge(rng, B, eb)
    else:
        raise ValueError(kind)
    return R_A, R_B, _unit(n), p_a, p_b


# ----------------------------------------------------------------------------- brute force


def shape_features(s):
    """Feature lists of one base polyhedron from its vertex list and face polygons only: fan
    triangles (T, 3) (vertex indices), the unit normal of each triangle's polygon (T, 3) (Newell's
    formula over the whole polygon: a sliver fan triangle's own cross product can be off by 1e-6
    rad, which would spoil the reference direction of a 1e-5 m gap), edges (E, 2) (each polygon
    side once)."""
    v = np.asarray(s.vertices, float)
    tris, normals, edges = [], [], set()
    for face in s.faces:
        f = [int(i) for i in face]
        newell = np.cross(v[f], v[f[1:] + f[:1]]).sum(axis=0)
        tris += [(f[0], f[j], f[j + 1]) for j in range(1, len(f) - 1)]
        normals += [newell / np.linalg.norm(newell)] * (len(f) - 2)
        edges |= {(min(a, b), max(a, b)) for a, b in zip(f, f[1:] + f[:1])}
    return np.array(tris), np.array(normals), np.array(sorted(edges))


def _pad(idx: np.ndarray, n: int) -> np.ndarray:
    """Pad an index list to length n by repeating its first entry (repeats leave a min unchanged)."""
    return np.concatenate([idx, np.repeat(idx[:1], n - len(idx), axis=0)])


def _dot(x, y):
    return np.einsum("...i,...i->...", x, y)


def _point_triangles(p, a, b, c, n):
    """Distance from points p to the planes (unit normal n) of triangles (a, b, c) where p
    projects inside the closed triangle, +inf elsewhere; and the foot points."""
    h = _dot(p - a, n)
    foot = p - h[..., None] * n
    inside = np.ones(h.shape, bool)
    for u, v in ((a, b), (b, c), (c, a)):
        inside &= _dot(np.cross(v - u, foot - u), n) >= 0.0
    return np.where(inside, np.abs(h), np.inf), foot


def _point_segments(p, a, b):
    e = b - a
    t = np.clip(_dot(p - a, e) / _dot(e, e), 0.0, 1.0)
    q = a + t[..., None] * e
    return np.linalg.norm(p - q, axis=-1), q


def _segment_segments(p1, q1, p2, q2):
    """Closest points of segments p1q1 and p2q2 (Ericson, Real-Time Collision Detection 5.1.9)."""
    d1, d2, r = q1 - p1, q2 - p2, p1 - p2
    a, e, f, c, b = _dot(d1, d1), _dot(d2, d2), _dot(d2, r), _dot(d1, r), _dot(d1, d2)
    den = a * e - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(den > 1e-14 * a * e, np.clip((b * f - c * e) / den, 0.0, 1.0), 0.0)
        t = (b * s + f) / e
        s = np.where(t < 0.0, np.clip(-c / a, 0.0, 1.0), np.where(t > 1.0, np.clip((b - c) / a, 0.0, 1.0), s))
    t = np.clip(t, 0.0, 1.0)
    ca, cb = p1 + s[..., None] * d1, p2 + t[..., None] * d2
    return np.linalg.norm(ca - cb, axis=-1), ca, cb


def _argmin_rows(d, pa, pb):
    P = len(d)
    d, pa, pb = d.reshape(P, -1), pa.reshape(P, -1, 3), pb.reshape(P, -1, 3)
    k = np.argmin(d, axis=1)
    r = np.arange(P)
    return d[r, k], pa[r, k], pb[r, k]


def brute_force(VA, TA, EA, VB, TB, EB):
    """Boundary distance and closest points of base polyhedra A and B, vectorised over pairs.

    V (P, nv, 3) world vertices; T (P, nt, 4, 3) triangle corners and unit normal; E (P, ne, 2, 3)
    edge ends.
    Returns d (P,), closest point on A (P, 3), on B (P, 3)."""
    cands = []
    for V, T, E, a_side in ((VA, TB, EB, True), (VB, TA, EA, False)):
        p = V[:, :, None, :]
        d, foot = _point_triangles(p, T[:, None, :, 0], T[:, None, :, 1], T[:, None, :, 2], T[:, None, :, 3])
        mine = np.broadcast_to(p, foot.shape)
        cands.append(_argmin_rows(d, mine, foot) if a_side else _argmin_rows(d, foot, mine))
        d, q = _point_segments(p, E[:, None, :, 0], E[:, None, :, 1])
        mine = np.broadcast_to(p, q.shape)
        cands.append(_argmin_rows(d, mine, q) if a_side else _argmin_rows(d, q, mine))
    cands.append(_argmin_rows(*_segment_segments(EA[:, :, None, 0], EA[:, :, None, 1],
                                                 EB[:, None, :, 0], EB[:, None, :, 1])))
    dist = np.stack([c[0] for c in cands], axis=1)
    best = np.argmin(dist, axis=1)
    r = np.arange(len(dist))
    return (dist[r, best], np.stack([c[1] for c in cands], axis=1)[r, best],
            np.stack([c[2] for c in cands], axis=1)[r, best])


def _nearest_first(keys, keep, *arrays):
    """Reorder features (axis 1) so that kept ones come first (by key) and cut to the chunk's
    largest kept count; what is left in beyond a pair's own kept features are real features or
    repeats of one, so they change no minimum."""
    order = np.argsort(np.where(keep, keys, np.inf), axis=1, kind="stable")
    k = int(keep.sum(axis=1).max())
    idx = order[:, :k]
    return [np.take_along_axis(a, idx.reshape(idx.shape + (1,) * (a.ndim - 2)), axis=1) for a in arrays]


def reference(shapes_of, x_a, R_a, x_b, R_b, n_dir, bound, chunk=100):
    """Float64 reference per pair: d (0 when the base polyhedra intersect), unit normal A -> B
    along the closest points (NaN when intersecting), intersect flag, closest points.

    shapes_of: (A shape, B shape) per pair; n_dir, bound: the slab direction and upper bound D of d
    used to skip far features (exact, see module docstring)."""
    pool = sorted({id(s): s for pair in shapes_of for s in pair}.values(), key=lambda s: s.name)
    sid = {id(s): k for k, s in enumerate(pool)}
    feats = [shape_features(s) for s in pool]
    nv = max(len(s.vertices) for s in pool)
    nt = max(len(f[0]) for f in feats)
    ne = max(len(f[2]) for f in feats)
    vpad = np.stack([np.asarray(s.vertices)[_pad(np.arange(len(s.vertices)), nv)] for s in pool])
    tpad = np.stack([_pad(f[0], nt) for f in feats])
    npad = np.stack([f[1][_pad(np.arange(len(f[1])), nt)] for f in feats])
    epad = np.stack([_pad(f[2], ne) for f in feats])
    # real (not padding) entries: padding repeats entry 0 and must not count as a kept feature
    real_v = np.arange(nv) < np.array([len(s.vertices) for s in pool])[:, None]
    real_t = np.arange(nt) < np.array([len(f[0]) for f in feats])[:, None]
    real_e = np.arange(ne) < np.array([len(f[2]) for f in feats])[:, None]
    n_pairs = len(shapes_of)
    ia = np.array([sid[id(p[0])] for p in shapes_of])
    ib = np.array([sid[id(p[1])] for p in shapes_of])
    x_b = x_b - x_a  # work relative to A's centre: round-off ~1e-16 m instead of ~1e-14 m at 100 m
    out = dict(d=np.empty(n_pairs), normal=np.full((n_pairs, 3), np.nan), intersect=np.zeros(n_pairs, bool),
               pa=np.empty((n_pairs, 3)), pb=np.empty((n_pairs, 3)))
    # sort the pairs by how many features survive the slab cut, so that each chunk is padded to
    # about its own size (vertex projections only: a triangle or edge survives with any corner)
    va = np.einsum("pij,pkj->pki", R_a, vpad[ia])
    vb = np.einsum("pij,pkj->pki", R_b, vpad[ib]) + x_b[:, None, :]
    pa_, pb_ = _dot(va, n_dir[:, None, :]), _dot(vb, n_dir[:, None, :])
    keep_a = pa_ >= (pb_.min(axis=1) - bound)[:, None]
    keep_b = pb_ <= (pa_.max(axis=1) + bound)[:, None]
    r = np.arange(n_pairs)[:, None]
    n_va, n_vb = (keep_a & real_v[ia]).sum(1), (keep_b & real_v[ib]).sum(1)
    r3 = r[:, :, None]
    n_ta = (keep_a[r3, tpad[ia]].any(2) & real_t[ia]).sum(1)
    n_tb = (keep_b[r3, tpad[ib]].any(2) & real_t[ib]).sum(1)
    n_ea = (keep_a[r3, epad[ia]].any(2) & real_e[ia]).sum(1)
    n_eb = (keep_b[r3, epad[ib]].any(2) & real_e[ib]).sum(1)
    cost = n_va * n_tb + n_vb * n_ta + n_ea * n_eb
    order = np.argsort(cost, kind="stable")
    for c0 in range(0, n_pairs, chunk):
        sl = order[c0:c0 + chunk]
        P = len(sl)
        rows = np.arange(P)[:, None]
        world = []
        for ish, x, R in ((ia[sl], np.zeros((P, 3)), R_a[sl]), (ib[sl], x_b[sl], R_b[sl])):
            V = np.einsum("pij,pkj->pki", R, vpad[ish]) + x[:, None, :]
            T = np.concatenate([V[rows[:, :, None], tpad[ish]], np.einsum("pij,pkj->pki", R, npad[ish])[:, :, None]], 2)
            world.append((V, T, V[rows[:, :, None], epad[ish]]))
        (VA, TA, EA), (VB, TB, EB) = world
        n, D = n_dir[sl], bound[sl]
        pva, pvb = _dot(VA, n[:, None, :]), _dot(VB, n[:, None, :])
        c_a, c_b = pva.max(axis=1), pvb.min(axis=1)
        lim_a, lim_b = (c_b - D)[:, None], (c_a + D)[:, None]
        key_t, key_e = _dot(TA[:, :, :3], n[:, None, None, :]).max(axis=2), _dot(EA, n[:, None, None, :]).max(axis=2)
        ra, rb = (real_v[ia[sl]], real_t[ia[sl]], real_e[ia[sl]]), (real_v[ib[sl]], real_t[ib[sl]], real_e[ib[sl]])
        va, = _nearest_first(-pva, (pva >= lim_a) & ra[0], VA)
        ta, = _nearest_first(-key_t, (key_t >= lim_a) & ra[1], TA)
        ea, = _nearest_first(-key_e, (key_e >= lim_a) & ra[2], EA)
        key_t, key_e = _dot(TB[:, :, :3], n[:, None, None, :]).min(axis=2), _dot(EB, n[:, None, None, :]).min(axis=2)
        vb, = _nearest_first(pvb, (pvb <= lim_b) & rb[0], VB)
        tb, = _nearest_first(key_t, (key_t <= lim_b) & rb[1], TB)
        eb, = _nearest_first(key_e, (key_e <= lim_b) & rb[2], EB)
        dist, pa, pb = brute_force(va, ta, ea, vb, tb, eb)
        with np.errstate(invalid="ignore", divide="ignore"):
            nrm = (pb - pa) / dist[:, None]
            # the separating plane through the closest points, to a tolerance covering the
            # direction's round-off (~1e-16 m / d over a ~1 m lever arm, ×100) and 1e-9 m; an
            # intersecting pair violates it by at least its penetration depth
            tol = np.maximum(1e-9, 1e-14 / dist)[:, None]
        sep = (dist > 1e-12) & (_dot(VA - pa[:, None, :], nrm[:, None, :]) <= tol).all(axis=1) & (
            _dot(VB - pb[:, None, :], nrm[:, None, :]) >= -tol).all(axis=1)
        out["d"][sl] = np.where(sep, dist, 0.0)
        out["normal"][sl] = np.where(sep[:, None], nrm, np.nan)
        out["intersect"][sl] = ~sep
        out["pa"][sl], out["pb"][sl] = pa + x_a[sl], pb + x_a[sl]
    return out


# ----------------------------------------------------------------------------- the scene


def build_pairs(seed=SEED, n_pairs=N_PAIRS, pool=None) -> dict:
    """Host-side pair set: shapes (random_pool unless given), COMs, orientations, construction
    direction n and gap s."""
    rng = np.random.default_rng(seed)
    pool = random_pool(rng) if pool is None else pool
    radius = np.array([s.radius for s in pool])
    ia = rng.integers(0, len(pool), n_pairs)
    ib = rng.integers(0, len(pool), n_pairs)
    kinds = rng.choice(list(KINDS), size=n_pairs, p=list(KINDS.values()))
    gap = radius[ia] + radius[ib]
    s = rng.uniform(-0.5, 1.5, n_pairs) * gap
    side = int(math.ceil(n_pairs ** (1 / 3)))
    x_a = np.stack(np.unravel_index(np.arange(n_pairs), (side, side, side)), axis=1) * SPACING
    R_a, R_b = np.empty((n_pairs, 3, 3)), np.empty((n_pairs, 3, 3))
    n, x_b = np.empty((n_pairs, 3)), np.empty((n_pairs, 3))
    for k in range(n_pairs):
        A, B = pool[ia[k]], pool[ib[k]]
        R_a[k], R_b[k], n[k], p_a, p_b = place_pair(kinds[k], A, B, rng)
        x_b[k] = x_a[k] + p_a + s[k] * n[k] - R_b[k] @ p_b
    return dict(pool=pool, ia=ia, ib=ib, kinds=kinds, gap=gap, s=s, x_a=x_a, x_b=x_b, R_a=R_a, R_b=R_b, n=n)


def build_simulator(pairs, device, **options):
    """All A bodies first, then all B bodies (so the pair's slot belongs to A and diag normals run
    A -> B); positions and orientations are written into the state directly."""
    pool, n_pairs = pairs["pool"], len(pairs["s"])
    b = ModelBuilder(gravity=(0.0, 0.0, 0.0))
    # restitution 1: no damping-ratio solve needed; stiffness and dt play no role in detection
    m = b.add_material(Material("ice", density=900.0, young=1.0e8, poisson=0.3, restitution=1.0))
    body = {}
    for side, key in ((0, "ia"), (1, "ib")):
        for k in range(len(pool)):
            sel = np.flatnonzero(pairs[key] == k)
            if len(sel) == 0:
                continue
            pos = pairs["x_a" if side == 0 else "x_b"][sel]
            if hasattr(b, "add_bodies"):
                ids = b.add_bodies(pool[k], pos, m)
            else:
                ids = [b.add_body(pool[k], m, position=p) for p in pos]
            body.update({(side, int(j)): int(i) for j, i in zip(sel, ids)})
    model, state = b.finalize(device)
    a = np.array([body[(0, k)] for k in range(n_pairs)])
    bb = np.array([body[(1, k)] for k in range(n_pairs)])
    x = np.empty((2 * n_pairs, 3))
    q = np.empty((2 * n_pairs, 4))
    x[a], x[bb] = pairs["x_a"], pairs["x_b"]
    q[a], q[bb] = Rotation.from_matrix(pairs["R_a"]).as_quat(), Rotation.from_matrix(pairs["R_b"]).as_quat()
    state.x.assign(x)
    state.q.assign(q)
    sim = Simulator(model, state, dt=1.0e-6, reference_speed=1.0, **options)  # builds the pair list from x, q
    return sim, a, bb


def kernel_pass(sim, a, b):
    """Evaluate contacts once (nothing moves) and read the diagnostics of each pair's slot."""
    c = sim.collision
    c.enable_diagnostics()
    sim.state.f.zero_()
    sim.state.t.zero_()
    c.contact(sim.bodies, sim.law)  # also adds each pair's total force to f (one partner per body)
    M = c.M
    count, other = c.pairs.count.numpy(), c.pairs.other.numpy()
    slot = a * M
    listed = (count[a] == 1) & (other[slot] == b) & (count[b] == 0)
    return dict(listed=listed, count=c.diag.count.numpy()[slot], depth=c.diag.depth.numpy()[slot],
                normal=c.diag.normal.numpy()[slot], errors=c.errors.numpy().copy(),
                x=sim.state.x.numpy(), q=sim.state.q.numpy(), f_b=sim.state.f.numpy()[b])


_CACHE = {}


@pytest.fixture(scope="module", params=DEVICES)
def run(request):
    t0 = time.perf_counter()
    if "pairs" not in _CACHE:
        _CACHE["pairs"] = build_pairs()
    pairs = _CACHE["pairs"]
    sim, a, b = build_simulator(pairs, request.param)
    t1 = time.perf_counter()
    k = kernel_pass(sim, a, b)
    t2 = time.perf_counter()
    if "ref" not in _CACHE:
        # from the state as the simulator holds it (read back from the device)
        x, R = k["x"], Rotation.from_quat(k["q"]).as_matrix()
        _CACHE["ref"] = reference([(pairs["pool"][i], pairs["pool"][j]) for i, j in zip(pairs["ia"], pairs["ib"])],
                                  x[a], R[a], x[b], R[b], pairs["n"], np.abs(pairs["s"]) + D_EXTRA)
    t3 = time.perf_counter()
    ref = _CACHE["ref"]
    print(f"\n[{request.param}] build {t1 - t0:.1f} s, kernel {t2 - t1:.2f} s, reference {t3 - t2:.1f} s")
    return dict(pairs=pairs, k=k, ref=ref, delta=pairs["gap"] - ref["d"], x_a=k["x"][a], x_b=k["x"][b],
                device=request.param)


# ----------------------------------------------------------------------------- tests


def _angle(u, v):
    """Angle between unit vectors, accurate near 0 (arccos loses half the digits there)."""
    return np.arctan2(np.linalg.norm(np.cross(u, v), axis=-1), _dot(u, v))


def test_reference_reproduces_construction(run):
    """The brute force agrees with the construction: d = s for s > 0, along n; pairs pushed
    together (s < 0) intersect. Guards the reference itself."""
    p, ref = run["pairs"], run["ref"]
    pos = p["s"] > 0
    assert not ref["intersect"][pos].any()
    err = np.abs(ref["d"][pos] - p["s"][pos])
    ang = _angle(ref["normal"][pos], p["n"][pos])
    print(f"reference vs construction: |d - s| <= {err.max():.2e} m, angle <= {ang.max():.2e} rad; "
          f"{ref['intersect'][~pos].mean():.1%} of the s < 0 pairs intersect")
    # two float64 evaluations of the same exact gap (round-off ~1e-16 m relative to x_A; the
    # construction's COMs at up to 110 m carry ~1e-14 m)
    assert err.max() < 1e-11
    assert ang.max() < TOL_ANGLE
    # most pushed-together pairs must really intersect, or the deep-overlap tests test little
    # (a point pushed through a thin corner can miss the other body)
    assert ref["intersect"][~pos].mean() > 0.9


def test_pair_list_holds_every_pair(run):
    """Each pair is in its A body's slot list, alone; no pair-list, history-pool or NaN flag."""
    k = run["k"]
    assert k["listed"].all(), f"{(~k['listed']).sum()} pairs missing from the pair list"
    e = k["errors"]
    assert e[kc.ERR_PAIR_OVERFLOW] == 0 and e[kc.ERR_POOL_OVERFLOW] == 0 and e[kc.ERR_NAN_BODY] == 0, e


def test_sub_contact_list_overflow_raises(run):
    """A sub-contact list too small for the pairs' candidate features stops the run with an error
    naming the parameter and family; the default capacity holds every pair of this test."""
    k, pairs = run["k"], run["pairs"]
    assert k["errors"][kc.ERR_POOL_OVERFLOW] == 0
    for family in ("vertex", "edge"):
        sim, _, _ = build_simulator(pairs, run["device"], **{f"{family}_candidates_per_body": 1})
        sim.step()
        # at one entry per body the edge-pair work list (same parameter) overflows first
        what = "vertex family" if family == "vertex" else "edge-pair work list"
        with pytest.raises(SimulationError, match=f"{what}.*{family}_candidates_per_body"):
            sim.check()
    # the crossing queue alone (pairs of edges that passed edge_vs_edge): flagged as the work list
    sim, _, _ = build_simulator(pairs, run["device"])
    sim.collision.edge_work.cross_edge = wp.zeros(4, dtype=wp.int32, device=run["device"])
    sim.step()
    assert sim.collision.errors.numpy()[kc.ERR_POOL_OVERFLOW] == kc.ERR_EDGE_WORK_BIT
    with pytest.raises(SimulationError, match="edge-pair work list.*edge_candidates_per_body"):
        sim.check()
    # the edge family alone: a work list that holds every item, a pool of one entry per body
    sim, _, _ = build_simulator(pairs, run["device"], edge_candidates_per_body=1)
    work, cap = sim.collision.edge_work, 64 * sim.model.n_bodies
    for name in ("slot", "edge", "cross_edge", "cross_entry"):  # cross_entry: any guess serves
        setattr(work, name, wp.zeros(cap, dtype=wp.int32, device=run["device"]))
    work.crossing.slot = wp.zeros(cap, dtype=wp.int32, device=run["device"])
    work.live.slot = wp.zeros(cap, dtype=wp.int32, device=run["device"])
    work.may_cross = wp.zeros(cap, dtype=wp.uint64, device=run["device"])
    sim.step()
    assert sim.collision.errors.numpy()[kc.ERR_POOL_OVERFLOW] == 2
    with pytest.raises(SimulationError, match="edge family.*edge_candidates_per_body"):
        sim.check()


def test_contact_iff_overlap(run):
    """Contact found (diag.count > 0) iff δ = r_A + r_B − d > 0, outside the band |δ| < BAND."""
    found, delta = run["k"]["count"] > 0, run["delta"]
    missed = np.flatnonzero(~found & (delta > BAND))
    spurious = np.flatnonzero(found & (delta < -BAND))
    in_band = np.abs(delta) < BAND
    kinds = run["pairs"]["kinds"]
    print(f"{(delta > 0).sum()} in contact ({run['ref']['intersect'].sum()} intersecting), "
          f"{(delta <= 0).sum()} apart, {in_band.sum()} in the band; smallest |δ| {np.abs(delta).min():.2e} m; "
          f"missed {len(missed)}, spurious {len(spurious)}")
    assert len(missed) == 0, f"missed contacts: pairs {missed[:10]} ({kinds[missed[:10]]}), δ = {delta[missed[:10]]}"
    assert len(spurious) == 0, (f"spurious contacts: pairs {spurious[:10]} ({kinds[spurious[:10]]}), "
                                f"δ = {delta[spurious[:10]]}")


def test_overlap_and_normal_of_separated_pairs(run):
    """Separated base polyhedra in contact: the deepest sub-contact's overlap equals r_A + r_B − d
    and its normal is the closest-point direction A -> B."""
    k, ref, delta = run["k"], run["ref"], run["delta"]
    sel = ~ref["intersect"] & (delta > BAND) & (k["count"] > 0)
    kinds = run["pairs"]["kinds"]
    err = np.abs(k["depth"] - delta)
    ang = _angle(k["normal"], ref["normal"])
    for kind in KINDS:
        s = sel & (kinds == kind)
        print(f"  {kind:14s} n={s.sum():5d}  max |δ err| {err[s].max():.2e} m  max angle {ang[s].max():.2e} rad")
    bad = np.flatnonzero(sel & ~(err <= TOL_DEPTH))
    assert len(bad) == 0, (f"{len(bad)} overlaps off by more than {TOL_DEPTH} m: pairs {bad[:10]} ({kinds[bad[:10]]}), "
                           f"kernel {k['depth'][bad[:10]]}, reference {delta[bad[:10]]}")
    bad = np.flatnonzero(sel & ~(ang <= TOL_ANGLE))
    assert len(bad) == 0, (f"{len(bad)} normals off by more than {TOL_ANGLE} rad: pairs {bad[:10]} "
                           f"({kinds[bad[:10]]}), angle {ang[bad[:10]]}")


def test_deep_overlap_found_and_bounded(run):
    """Intersecting base polyhedra (d = 0): a contact is found, with a finite overlap in
    (0, r_A + r_B + |s|] and a finite unit normal.

    Upper bound: a point of one base polyhedron inside the other lies within |s| of its boundary
    (both bodies lie on their own side of support planes |s| apart along n), so no correct
    sub-contact overlap exceeds r_A + r_B + |s|."""
    k, ref, p = run["k"], run["ref"], run["pairs"]
    sel = ref["intersect"]
    assert sel.sum() > 2000  # the deep case is well sampled
    kinds = p["kinds"]
    lost = np.flatnonzero(sel & (k["count"] == 0))
    assert len(lost) == 0, f"{len(lost)} intersecting pairs without contact: {lost[:10]} ({kinds[lost[:10]]})"
    depth, normal = k["depth"][sel], k["normal"][sel]
    assert np.isfinite(depth).all() and np.isfinite(normal).all() and np.isfinite(k["f_b"][sel]).all()
    np.testing.assert_allclose(np.linalg.norm(normal, axis=1), 1.0, atol=1e-12)
    excess = depth - (p["gap"][sel] + np.abs(p["s"][sel]))
    print(f"deep: {sel.sum()} pairs, overlap / (r_A + r_B) in [{(depth / p['gap'][sel]).min():.3f}, "
          f"{(depth / p['gap'][sel]).max():.3f}], largest excess over r_A + r_B + |s|: {excess.max():.2e} m")
    assert (depth > 0).all()
    assert excess.max() <= 1e-12, f"overlap above r_A + r_B + |s| by {excess.max():.2e} m"


CROSSED_EDGES = (
    "kernels/contact.py edge_sub_contact: the normal and overlap of an edge pair come from "
    "vertex_vs_polyhedron(P_A, crossing point on B's edge), accepted when that feature is edge a or one of its "
    "two faces. Two deep-overlap rules fix most pairs whose edges have passed through each other: the common "
    "normal when the edges are a Minkowski edge pair behind each other with A's point inside P_B "
    "(crossed_normal; test_crossed_edges_take_the_common_normal), and no sub-contact for a back edge of B "
    "inside P_A. 68 of 2507 intersecting pairs had their deepest normal pointing from B to A before them, 24 "
    "now, always an edge pair, mostly with B's point outside P_A beyond the face of a that looks away from B "
    "and A's point outside P_B: dropping those too (a rule tried) leaves 2 deep pairs with no sub-contact at "
    "all.")


@pytest.mark.xfail(strict=True, reason=CROSSED_EDGES)
def test_deep_overlap_normal_points_from_a_to_b(run):
    """Intersecting base polyhedra: the deepest sub-contact's normal points from A toward B.

    Why n·(x_B − x_A) > 0 must hold: the true penetration depth is <= |s| <= 0.5 (r_A + r_B) < 2 cm,
    while along any direction ν with ν·(x_B − x_A) <= 0 the two bodies overlap by at least the sum
    of their support distances from the COMs (> 0.1 m here), so a normal with n·(x_B − x_A) <= 0
    pushes each body through the other."""
    k, ref, p = run["k"], run["ref"], run["pairs"]
    sel = ref["intersect"]
    axis = run["x_b"] - run["x_a"]
    cos = _dot(k["normal"], axis) / np.linalg.norm(axis, axis=1)
    bad = np.flatnonzero(sel & ~(cos > 0.0))
    print(f"deep: min cos(normal, x_B - x_A) {cos[sel].min():+.3f}; {len(bad)} pointing from B to A")
    assert len(bad) == 0, f"{len(bad)} deep contacts with a normal from B to A: {bad[:10]} ({p['kinds'][bad[:10]]})"


HANDOVER_FORCE = (
    "Net contact force on B points toward A in 11 of 4992 SEPARATED pairs in contact (cos with the "
    "closest-point direction down to -0.38) and in 69 of 2507 intersecting pairs (92 before the deep-overlap "
    "rules of the crossed-edge xfail above). Separated pairs: "
    "every sub-contact normal has a positive component along the closest-point direction (each joins a "
    "point of B to a point of A across the separating slab), so the backward part is the hand-over term "
    "-phi grad(w) that the force kernels add (kernels/handover.py: margin_gradient for vertex support-margin "
    "weights, edge_end_weight for edge-pair end weights): an end margin uses unit(q - v) with |q - v| ~ "
    "the base-polyhedron gap, so |grad w| ~ 1/(blend |q - v|) dwarfs k_n delta^1.5 when r >> gap. Measured "
    "before the analytic gradients (energy differences, same model): 14 separated pairs, min cos -0.69; "
    "with law.blend = 1e-6 (sharp weights) no separated failure (min cos +0.78), 37 intersecting ones "
    "(crossed edges, see the xfail above); |F| with blend 0.1 was up to 100x (> 2x in 293 of 4992 "
    "separated pairs) the sharp-weight force, a stiffness the stable dt (from k_n) does not cover.")


@pytest.mark.xfail(strict=True, reason=HANDOVER_FORCE)
def test_net_force_pushes_bodies_apart(run):
    """SPEC §3: no attraction, and a correctly directed force at deep overlap. Zero velocities, so
    the force on B is purely elastic. Separated pairs: F_B · n_ref > 0 (n_ref the closest-point
    direction). Intersecting pairs: F_B · (x_B − x_A) > 0 (reason in the test above)."""
    k, ref = run["k"], run["ref"]
    f = k["f_b"]
    sep = ~ref["intersect"] & (k["count"] > 0)
    deep = ref["intersect"]
    with np.errstate(invalid="ignore"):
        c_sep = _dot(f, ref["normal"]) / np.linalg.norm(f, axis=1)
        axis = run["x_b"] - run["x_a"]
        c_deep = _dot(f, axis) / np.linalg.norm(f, axis=1) / np.linalg.norm(axis, axis=1)
    bad_sep = np.flatnonzero(sep & ~(c_sep > 0))
    bad_deep = np.flatnonzero(deep & ~(c_deep > 0))
    print(f"net force toward A: {len(bad_sep)} separated pairs (min cos {np.nanmin(c_sep[sep]):+.3f}), "
          f"{len(bad_deep)} intersecting pairs (min cos {np.nanmin(c_deep[deep]):+.3f})")
    assert len(bad_sep) == 0 and len(bad_deep) == 0


def test_crossed_edges_take_the_common_normal(device):
    """Two cubes with crossed 90° edges (A's top edge along x, B's bottom edge along y), pushed
    through each other by D along z: the deepest sub-contact is that edge pair, its normal is the
    common normal +z (out of A, into B) and its overlap r_A + r_B + min(D, depths of the two
    closest points in the other base polyhedron) = r_A + r_B + D/√2. The crossing-point rule alone
    gives a face normal of A at 45° from it (same overlap), so the normal tells the two apart.
    (Four more edge pairs touch at δ = r_A + r_B, weight 0.06: b piercing A's two top faces at
    their end edges, in mirror pairs, so the net force on B stays along z.)"""
    r, half, D = 0.01, 0.2, 0.004
    b = ModelBuilder(gravity=(0.0, 0.0, 0.0))
    m = b.add_material(Material("ice", density=900.0, young=1.0e8, poisson=0.3, restitution=1.0))
    cube = shapes.box((2 * half, 2 * half, 2 * half), r)
    top = (half - r) * math.sqrt(2.0)  # centre to the base edge of the cube turned 45° (P = Q inset by r)
    b.add_body(cube, m, position=(0.0, 0.0, -top), orientation=Rotation.from_euler("x", 45, degrees=True).as_quat())
    b.add_body(cube, m, position=(0.0, 0.0, top - D), orientation=Rotation.from_euler("y", 45, degrees=True).as_quat())
    model, state = b.finalize(device)
    sim = Simulator(model, state, dt=1.0e-6, reference_speed=1.0)
    c = sim.collision
    c.enable_diagnostics()
    c.contact(sim.bodies, sim.law)
    slot = int(np.flatnonzero(c.diag.count.numpy() > 0)[0])
    # the normal: two unit vectors from float64 rotations (round-off ~1e-16); the 45° face normal
    # of the crossing-point rule is 0.79 rad away
    assert _angle(c.diag.normal.numpy()[slot], np.array([0.0, 0.0, 1.0])) < 1e-9
    # overlap: 2 r + D/√2 from positions of ~0.3 m (round-off ~1e-16 m)
    assert c.diag.depth.numpy()[slot] == pytest.approx(2 * r + D / math.sqrt(2.0), abs=1e-12)
    f = sim.state.f.numpy()
    assert f[1, 2] > 0.0 and np.abs(f[1, :2]).max() < 1e-9 * f[1, 2]


def test_shapes_beyond_the_bit_widths():
    """Hulls of 60-90 points (128-160 vertices: more than OUTSIDE_BITS = 64 vertices and
    EDGE_BITS = 64 edges), where the candidate list lists the vertices past those widths always
    and tests the edges past them one by one by their reach (the far path): the same detection
    guarantees as the main pair set (contact iff overlap outside the band; exact overlap and
    normal for separated pairs), on 400 random pairs (CPU)."""
    from dpdem_warp.kernels.contact_candidates import EDGE_BITS
    from dpdem_warp.kernels.narrow_phase import OUTSIDE_BITS

    pool = random_pool(np.random.default_rng(SEED + 1), n_shapes=4, points=(60, 91))
    assert min(len(s.vertices) for s in pool) > OUTSIDE_BITS and min(len(s.edges) for s in pool) > EDGE_BITS
    pairs = build_pairs(SEED + 2, 400, pool=pool)
    # vertices past OUTSIDE_BITS are always listed (~64 entries per body here): the default 32
    # entries per body overflow (and say so), so the list gets room for them
    sim, a, b = build_simulator(pairs, "cpu", vertex_candidates_per_body=128)
    k = kernel_pass(sim, a, b)
    assert k["listed"].all() and not k["errors"].any()
    x, R = k["x"], Rotation.from_quat(k["q"]).as_matrix()
    ref = reference([(pool[i], pool[j]) for i, j in zip(pairs["ia"], pairs["ib"])], x[a], R[a], x[b], R[b],
                    pairs["n"], np.abs(pairs["s"]) + D_EXTRA)
    delta = pairs["gap"] - ref["d"]
    found = k["count"] > 0
    assert not (~found & (delta > BAND)).any() and not (found & (delta < -BAND)).any()
    sel = ~ref["intersect"] & (delta > BAND)
    assert sel.sum() > 100  # separated pairs in contact are well sampled
    assert np.abs(k["depth"][sel] - delta[sel]).max() <= TOL_DEPTH
    assert _angle(k["normal"][sel], ref["normal"][sel]).max() <= TOL_ANGLE

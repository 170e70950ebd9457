"""The closest-feature hint (narrow_phase.hinted_hit, vertex_vs_polyhedron_hinted): a hinted
feature is accepted only where the full search (vertex_vs_polyhedron) would return that same
feature, and then with the same answer; a wrong or garbage hint changes nothing.

Shapes: a box, a hexagonal prism and convex hulls of random points (3 seeds); points: uniform in
a box 1.6 × the bounding radius around each shape (about a third inside P), plus points just
outside a face, an edge and a vertex. Every point is tried with every feature of its shape as the
hint (each face, edge and vertex) and with out-of-range and negative hints, so a region test with
a wrong sign or a wrong face slot accepts a wrong feature somewhere and fails."""
from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from dpdem_warp import shapes
from dpdem_warp.builder import pack_shapes
from dpdem_warp.kernels.geometry import ShapeGeometry
from dpdem_warp.kernels.narrow_phase import (HINT_CHECKED, KIND_EDGE, KIND_FACE, KIND_VERTEX, VertexHit, hinted_hit,
                                             hint_of, vertex_vs_polyhedron, vertex_vs_polyhedron_hinted)

N_POINTS = 1500  # per shape


def hint_shapes() -> list:
    rng = np.random.default_rng(7)
    out = [shapes.box((0.3, 0.2, 0.1), 0.01), shapes.regular_prism(6, 0.2, 0.15, 0.01)]
    for n in (8, 14, 30):
        out.append(shapes.convex_hull(rng.normal(0.0, 0.2, (n, 3)), 0.005))
    return out




@wp.kernel
def hint_trials(g: ShapeGeometry, shape: wp.array(dtype=wp.int32), pts: wp.array(dtype=wp.vec3d),
                hints: wp.array2d(dtype=wp.int32), full_hit: wp.array(dtype=VertexHit),
                accepted: wp.array2d(dtype=wp.int32), agrees: wp.array2d(dtype=wp.int32),
                same_as_full: wp.array2d(dtype=wp.int32), checked_same: wp.array2d(dtype=wp.int32),
                sep_err: wp.array2d(dtype=wp.float64)):
    """Point i against hint j: accepted by hinted_hit; if so, whether it names the full search's
    feature; whether vertex_vs_polyhedron_hinted returns the full answer bit for bit; whether the
    accepted hint + HINT_CHECKED (its region tests skipped) gives the same hit bit for bit; |Δ sep|."""
    i, j = wp.tid()
    s = shape[i]
    p = pts[i]
    tol = wp.float64(1.0e-9) * g.bound[s]
    full = vertex_vs_polyhedron(g, s, p, tol, wp.float64(1.0e300))
    full_hit[i] = full
    h = hinted_hit(g, s, p, tol, hints[i, j])
    accepted[i, j] = int(h.kind >= 0)
    agrees[i, j] = int(h.kind == full.kind and h.feature == full.feature)
    if h.kind >= 0:
        c = hinted_hit(g, s, p, tol, hints[i, j] + HINT_CHECKED)
        checked_same[i, j] = int(c.kind == h.kind and c.feature == h.feature and c.sep == h.sep
                                 and c.point == h.point and c.normal == h.normal)
    r = vertex_vs_polyhedron_hinted(g, s, p, tol, wp.float64(1.0e300), hints[i, j])
    exact = r.kind == full.kind and r.feature == full.feature and r.sep == full.sep
    exact = exact and r.point == full.point and r.normal == full.normal
    same_as_full[i, j] = int(exact)
    sep_err[i, j] = wp.abs(r.sep - full.sep) + wp.length(r.point - full.point)


def points_around(s, rng, n):
    """Uniform points around shape s, and points just off a face centre, an edge middle and a
    vertex (0.1-1 × r out along the feature's outward direction)."""
    b = s.bounding_radius
    p = rng.uniform(-0.8 * b, 0.8 * b, (n, 3))
    near = []
    for f, face in enumerate(s.faces):
        near.append(s.vertices[face].mean(axis=0) + rng.uniform(0.1, 1.0) * s.radius * s.face_normals[f])
    for (a, c), (f1, f2) in zip(s.edges, s.edge_faces):
        n_e = s.face_normals[f1] + s.face_normals[f2]
        near.append(0.5 * (s.vertices[a] + s.vertices[c]) + rng.uniform(0.1, 1.0) * s.radius * n_e / np.linalg.norm(n_e))
    centre = s.vertices.mean(axis=0)
    for v in s.vertices:
        d = v - centre
        near.append(v + rng.uniform(0.1, 1.0) * s.radius * d / np.linalg.norm(d))
    return np.vstack([p, np.array(near)])


def test_hint_is_accepted_only_for_the_full_searchs_feature(device):
    rng = np.random.default_rng(11)
    shp = hint_shapes()
    g = pack_shapes(shp, device)
    pts, owner, hint_rows = [], [], []
    n_hints = max(len(s.faces) + len(s.edges) + len(s.vertices) for s in shp) + 3
    for k, s in enumerate(shp):
        p = points_around(s, rng, N_POINTS)
        every = ([4 * f + KIND_FACE for f in range(len(s.faces))] + [4 * e + KIND_EDGE for e in range(len(s.edges))]
                 + [4 * v + KIND_VERTEX for v in range(len(s.vertices))] + [-1, 4 * 200 + KIND_EDGE, 3])
        row = np.full(n_hints, -1, dtype=np.int32)
        row[: len(every)] = every
        pts.append(p)
        owner.append(np.full(len(p), k, dtype=np.int32))
        hint_rows.append(np.repeat(row[None, :], len(p), axis=0))
    pts, owner, hint_rows = np.vstack(pts), np.concatenate(owner), np.vstack(hint_rows)
    m = len(pts)
    full = wp.zeros(m, dtype=VertexHit, device=device)
    outs = [wp.zeros((m, n_hints), dtype=wp.int32, device=device) for _ in range(4)]
    err = wp.zeros((m, n_hints), dtype=wp.float64, device=device)
    wp.launch(hint_trials, (m, n_hints), [g, wp.array(owner, dtype=wp.int32, device=device),
                                          wp.array(pts, dtype=wp.vec3d, device=device),
                                          wp.array(hint_rows, dtype=wp.int32, device=device), full, *outs, err],
              device=device)
    accepted, agrees, same, checked_same = (o.numpy().astype(bool) for o in outs)
    err = err.numpy()
    fh = full.numpy()
    kind, feature, sep = fh["kind"], fh["feature"], fh["sep"]
    # a hint is accepted only if it names the feature the full search returns
    assert not (accepted & ~agrees).any(), f"{(accepted & ~agrees).sum()} wrong features accepted"
    # an accepted hint, marked as checked (the vertex screen's, for the force kernel), gives the
    # same hit bit for bit without its region tests
    assert checked_same[accepted].all(), f"{(accepted & ~checked_same).sum()} checked hits differ"
    # a hint that is not accepted changes nothing, bit for bit (the full search runs)
    assert same[~accepted].all()
    # an accepted face or edge hint gives the full search's answer bit for bit (same formulas);
    # a vertex hint gives the vertex itself, where the search gives a + 1·(b − a) from one of its
    # edges: a few ulps of a 0.3 m shape (5e-17 m each), bounded here by 1e-15 m
    face_or_edge = np.isin(kind, (KIND_FACE, KIND_EDGE))[:, None]
    assert same[accepted & face_or_edge].all()
    assert (err[accepted] < 1e-15).all(), err[accepted].max()
    # the right hint is accepted for nearly every point outside P that is not within 4 tol of it or
    # of a region boundary; inside P (sep <= 0) never (the search there needs every face)
    right = hint_rows == (4 * feature + kind)[:, None]
    outside = sep > 0.0
    taken = (accepted & right).any(axis=1)
    assert not taken[~outside].any()
    assert taken[outside].mean() > 0.99, taken[outside].mean()
    # every kind of feature is exercised, inside points too
    for k in (KIND_FACE, KIND_EDGE, KIND_VERTEX):
        assert (taken & (kind == k)).sum() > 50, k
    assert (~outside).sum() > 500


@wp.kernel
def cutoff_trials(g: ShapeGeometry, pts: wp.array(dtype=wp.vec3d), cutoff: wp.float64,
                  full_sep: wp.array(dtype=wp.float64), hinted_sep: wp.array(dtype=wp.float64)):
    """The caller's contract with a cutoff: beyond it, only 'farther than cutoff' counts."""
    i = wp.tid()
    tol = wp.float64(1.0e-9) * g.bound[0]
    full = vertex_vs_polyhedron(g, 0, pts[i], tol, cutoff)
    h = vertex_vs_polyhedron(g, 0, pts[i], tol, wp.float64(1.0e300))
    full_sep[i] = full.sep
    hinted_sep[i] = vertex_vs_polyhedron_hinted(g, 0, pts[i], tol, cutoff, hint_of(h)).sep


def test_hinted_search_keeps_the_cutoff_contract(device):
    """With the right hint and a cutoff: the answer is 'past the cutoff' exactly when the full
    search's is, and equal to it otherwise."""
    s = hint_shapes()[3]
    g = pack_shapes([s], device)
    pts = points_around(s, np.random.default_rng(5), 3000)
    cutoff = 0.05 * s.bounding_radius
    a = wp.zeros(len(pts), dtype=wp.float64, device=device)
    b = wp.zeros(len(pts), dtype=wp.float64, device=device)
    wp.launch(cutoff_trials, len(pts), [g, wp.array(pts, dtype=wp.vec3d, device=device), cutoff, a, b], device=device)
    a, b = a.numpy(), b.numpy()
    past = a > cutoff
    assert np.array_equal(past, b > cutoff)
    assert past.sum() > 100 and (~past).sum() > 100
    assert np.abs(a[~past] - b[~past]).max() < 1e-15


if __name__ == "__main__":
    pytest.main([__file__, "-q"])

"""Hand-over weight gradients (kernels/handover.py) against central differences of the weight.

A sub-contact's elastic energy is U = w φ; the kernel adds −φ ∇w to the Hertz force, with ∇w over
the rigid motions (x_A, θ_A, x_B, θ_B) given analytically for vertex sub-contacts
(margin_gradient: vertex on a face, an edge or a vertex of P) and, for edge pairs, by the product
rule over the four end margins (edge_end_weight). Here ∇w is recomputed by central
differences of `sub_contact(...).weight` over the 12 rigid degrees of freedom, on the random pairs of test_detection (every kind
of closest feature, separations around contact). A dropped or mis-signed term (say the rotation
of P's edge, or the slide of n along an edge) gives O(1) errors on a large share of the
sub-contacts. The differences are taken at two steps (1e-7 and 1e-8 of the body sizes); the few
sub-contacts where the two disagree sit within a step of a kink of the weight (a closest point
reaching a segment end, a change of validity) and are excluded, counted and bounded.
"""
from __future__ import annotations

import os
import sys

import numpy as np
import warp as wp

from dpdem_warp.kernels.contact import F0, F1, Bodies, ContactLaw, sub_contact
from dpdem_warp.kernels.geometry import ShapeGeometry

sys.path.insert(0, os.path.dirname(__file__))
from test_detection import build_pairs, build_simulator  # noqa: E402

N_PAIRS = 2000
vec_grad = wp.types.vector(length=12, dtype=wp.float64)
DEEP = 0.9  # δ/(r_A + r_B) above which the vertex gradient is floored on purpose (see margin_gradient's caller)


@wp.func
def weight_at(geom: ShapeGeometry, sa: int, sb: int, k: int, xa: wp.vec3d, qa: wp.quatd, xb: wp.vec3d, qb: wp.quatd,
              blend: wp.float64) -> wp.float64:
    """The weight, or -1e9 where the sub-contact is not valid (so a step across its edge shows as
    unconverged differences)."""
    g = sub_contact(geom, sa, sb, k, xa, qa, xb, qb, blend)
    if g.valid == 0:
        return wp.float64(-1.0e9)
    return g.weight


@wp.kernel
def gradient_errors(geom: ShapeGeometry, bodies: Bodies, law: ContactLaw, a_ids: wp.array(dtype=wp.int32),
                    b_ids: wp.array(dtype=wp.int32), err: wp.array(dtype=wp.float64, ndim=2),
                    family: wp.array(dtype=wp.int32, ndim=2)):
    """Per pair and feature k: relative error of the kernel's ∇w (-1 where the weight is 0, 1 or deep)."""
    i, k = wp.tid()
    a = a_ids[i]
    b = b_ids[i]
    sa = bodies.shape[a]
    sb = bodies.shape[b]
    err[i, k] = wp.float64(-1.0)
    nv = geom.vert_count[sa] + geom.vert_count[sb]
    if k >= nv + geom.edge_count[sa] * geom.edge_count[sb]:
        return
    xa = bodies.x[a]
    xb = bodies.x[b]
    qa = bodies.q[a]
    qb = bodies.q[b]
    g = sub_contact(geom, sa, sb, k, xa, qa, xb, qb, law.blend)
    if g.valid == 0 or g.weight >= F1 or g.delta > wp.float64(DEEP) * (geom.radius[sa] + geom.radius[sb]):
        return
    family[i, k] = int(k >= nv)
    la = geom.bound[sa]
    lb = geom.bound[sb]
    h = wp.float64(1.0e-7) * (la + lb)
    # the 24 perturbed poses at two steps, h and h/10, in one loop (one call site: the sub-contact
    # is compiled once); where the two disagree the weight is not smooth within the step (a change
    # of closest point or of validity) and differences are no gradient there
    grad = vec_grad()
    fine = vec_grad()
    for m in range(48):
        slot = (m % 24) / 2  # 0-2 x_A, 3-5 x_B, 6-8 θ_A, 9-11 θ_B
        sign = wp.float64(1.0) - wp.float64(2.0) * wp.float64(m % 2)
        hs = h
        if m >= 24:
            hs = wp.float64(0.1) * h
        e = wp.vec3d(F0, F0, F0)
        e[slot % 3] = F1
        pxa = xa
        pxb = xb
        pqa = qa
        pqb = qb
        step = hs
        if slot < 3:
            pxa = xa + sign * hs * e
        elif slot < 6:
            pxb = xb + sign * hs * e
        elif slot < 9:
            step = hs / la
            pqa = wp.quat_from_axis_angle(e, sign * step) * qa
        else:
            step = hs / lb
            pqb = wp.quat_from_axis_angle(e, sign * step) * qb
        d = sign * weight_at(geom, sa, sb, k, pxa, pqa, pxb, pqb, law.blend) / (wp.float64(2.0) * step)
        if m < 24:
            grad[slot] = grad[slot] + d
        else:
            fine[slot] = fine[slot] + d
    # torques per unit length of the body, so that every slot weighs like a force
    dw = vec_grad(g.dw_xa[0], g.dw_xa[1], g.dw_xa[2], g.dw_xb[0], g.dw_xb[1], g.dw_xb[2],
                  g.dw_ta[0], g.dw_ta[1], g.dw_ta[2], g.dw_tb[0], g.dw_tb[1], g.dw_tb[2])
    scale = F0
    diff = F0
    spread = F0
    for c in range(12):
        w = F1
        if c >= 9:
            w = lb
        elif c >= 6:
            w = la
        scale += wp.abs(grad[c]) / w
        spread += wp.abs(grad[c] - fine[c]) / w
        diff += wp.abs(dw[c] - grad[c]) / w
    scale = wp.max(scale, wp.float64(1.0e-300))
    err[i, k] = diff / scale
    if spread > wp.float64(1.0e-4) * scale:
        err[i, k] = wp.float64(-2.0)  # not converged: excluded, and counted


def test_weight_gradients_match_differences(device):
    pairs = build_pairs(n_pairs=N_PAIRS)
    sim, a, b = build_simulator(pairs, device)
    geom = sim.model.geometry
    n_feat = int(max(2 * len(s.vertices) + len(s.edges) ** 2 for s in sim.model.shapes))
    err = wp.zeros((len(a), n_feat), dtype=wp.float64, device=device)
    family = wp.full((len(a), n_feat), -1, dtype=wp.int32, device=device)
    wp.launch(gradient_errors, (len(a), n_feat), [geom, sim.bodies, sim.law, wp.array(a, dtype=wp.int32, device=device),
                                                  wp.array(b, dtype=wp.int32, device=device), err, family],
              device=device)
    e, fam = err.numpy(), family.numpy()
    for name, f in (("vertex", 0), ("edge pair", 1)):
        v = e[(fam == f) & (e >= 0)]
        rough = int(((fam == f) & (e == -2.0)).sum())
        p50, p99 = np.percentile(v, [50, 99])
        print(f"{name}: {len(v)} blended sub-contacts, relative error median {p50:.2e}, 99% {p99:.2e}, "
              f"max {v.max():.2e}; {rough} where differences at h and h/10 disagree (excluded)")
        assert len(v) >= 300, f"too few blended {name} sub-contacts ({len(v)}) to test"
        # the excluded ones sit within a step of a kink of the weight: they must stay rare
        assert rough <= 0.05 * (len(v) + rough), f"{rough} {name} sub-contacts with unconverged differences"
        # median: difference noise; 99 %: a wrong or missing term gives O(1) on most sub-contacts
        assert p50 < 1e-6 and p99 < 1e-4, f"{name} weight gradient disagrees with differences"

"""What filters run one step ahead would let through in the settled pile (docs/model-notes.md,
thirtieth session). Per counted step n: each body's pose predicted for step n+1 from step n's
velocities (x + v dt, q turned by w dt), the margin each body needed (|x' - x_pred| + bound ×
the angle between q' and q_pred, bound: its shape's bounding radius), and the entries the exact
filters pass at the actual pose n+1 (the planes pass's edge_vs_edge and planes_allow, over the
crossing pairs it tested at n+1; the screen's bounding-reach and face-plane tests, over every
vertex entry of the pairs the cull kept) against those the widened filters (kernels/filters_ahead.py) pass at the
predicted pose, for several margins: each body's own need, and uniform margins. A count, not a
timing: CPU is the default.

    python benchmarks/filter_margin.py --bodies 1e4 --steps 5 --json margin.json
"""
from __future__ import annotations

import argparse
import json
import platform
from pathlib import Path

import numpy as np
import warp as wp
from scipy.spatial.transform import Rotation

from bench_pour import build
from pile_tile import REFERENCE_SPEED
from dpdem_warp.kernels.contact_candidates import EdgeWork, b_edge_hit, planes_allow, posed_edge_item
from dpdem_warp.kernels.filters_ahead import edge_pair_may_pass_within, pair_motion, vertex_may_touch
from dpdem_warp.kernels.geometry import ShapeGeometry
from dpdem_warp.kernels.contact import PairList, SlotList, pose_of, vertex_point, vertex_side
from dpdem_warp.kernels.narrow_phase import beyond_a_plane, bounding_reach
from dpdem_warp.simulator import Simulator

UNIFORM = (1e-8, 1e-7, 1e-6, 1e-5)  # uniform margins counted besides the bodies' own [m]


@wp.struct
class TwoPoses:
    """Each body's pose predicted for step n+1 and its actual pose there, and its margin [m]."""

    shape: wp.array(dtype=wp.int32)
    x_pred: wp.array(dtype=wp.vec3d)
    q_pred: wp.array(dtype=wp.quatd)
    x_now: wp.array(dtype=wp.vec3d)
    q_now: wp.array(dtype=wp.quatd)
    margin: wp.array(dtype=wp.float64)


@wp.func
def tally(counts: wp.array(dtype=wp.int32), exact: bool, ahead: bool):
    """counts [0] the exact filter passes at the actual pose, [1] the widened one at the predicted,
    [2] the first and not the second (an entry one step late)."""
    if exact:
        wp.atomic_add(counts, 0, 1)
    if ahead:
        wp.atomic_add(counts, 1, 1)
    if exact and not ahead:
        wp.atomic_add(counts, 2, 1)


@wp.kernel
def edge_pairs(geom: ShapeGeometry, pairs: PairList, work: EdgeWork, tp: TwoPoses, counts: wp.array(dtype=wp.int32)):
    """The crossing pairs the planes pass tested at step n+1 (the kept ones and the count's)."""
    j = wp.tid()
    i = work.crossing.slot[j]
    eb = work.cross_edge[j]
    slot = work.slot[i]
    ea = work.edge[i]
    a = slot / pairs.max_per_body
    b = pairs.other[slot]
    sa = tp.shape[a]
    sb = tp.shape[b]
    it = posed_edge_item(geom, pose_of(sa, sb, tp.x_now[a], tp.q_now[a], tp.x_now[b], tp.q_now[b]), slot, ea)
    eh = b_edge_hit(geom, it, eb)
    pred = pose_of(sa, sb, tp.x_pred[a], tp.q_pred[a], tp.x_pred[b], tp.q_pred[b])
    m = pair_motion(geom, sa, sb, wp.length(pred.fr.t_ab), tp.margin[a], tp.margin[b])
    ahead = posed_edge_item(geom, pred, slot, ea)
    tally(counts, eh.valid != 0 and planes_allow(geom, it, eh), edge_pair_may_pass_within(geom, pred, ahead.a0, ahead.d, eb, m))


@wp.kernel
def vertex_entries(geom: ShapeGeometry, pairs: PairList, kept: SlotList, tp: TwoPoses,
                   counts: wp.array(dtype=wp.int32)):
    i, k = wp.tid()
    slot = kept.slot[i]
    a = slot / pairs.max_per_body
    b = pairs.other[slot]
    sa = tp.shape[a]
    sb = tp.shape[b]
    if k >= geom.vert_count[sa] + geom.vert_count[sb]:
        return
    v = vertex_side(geom, pose_of(sa, sb, tp.x_now[a], tp.q_now[a], tp.x_now[b], tp.q_now[b]), k)
    q = vertex_point(geom, v)
    gap = geom.radius[v.sv] + geom.radius[v.sp]
    exact = not (wp.length(q) > bounding_reach(geom, v.sp, gap) or beyond_a_plane(geom, v.sp, q, gap))
    pred = pose_of(sa, sb, tp.x_pred[a], tp.q_pred[a], tp.x_pred[b], tp.q_pred[b])
    w = vertex_side(geom, pred, k)
    apart = wp.length(pred.fr.t_ab)
    m = pair_motion(geom, sa, sb, apart, tp.margin[a], tp.margin[b])  # the vertex is A's
    if w.on_a == 0:
        m = pair_motion(geom, sb, sa, apart, tp.margin[b], tp.margin[a])
    tally(counts, exact, vertex_may_touch(geom, w.sp, vertex_point(geom, w), gap, m.shift))


def predicted(x, q, v, w, dt):
    """Poses one step on from velocities held constant: x + v dt, q turned by w dt (world)."""
    return x + v * dt, (Rotation.from_rotvec(w * dt) * Rotation.from_quat(q)).as_quat()


def needed_margin(x_pred, q_pred, x, q, bound):
    """Per body: |x - x_pred| + bound × the angle between q and q_pred [m]."""
    angle = (Rotation.from_quat(q) * Rotation.from_quat(q_pred).inv()).magnitude()
    return np.linalg.norm(x - x_pred, axis=1) + bound * angle


def count(sim, poses: TwoPoses, features: int) -> dict:
    """Both families' counts (tally) at these poses and margins."""
    c = sim.collision
    dev = sim.model.device
    out = {}
    for name, kernel, dims, struct in (("edge", edge_pairs, int(c.edge_work.crossing.n.numpy()[0]), c.edge_work),
                                       ("vertex", vertex_entries, (int(c.touching.n.numpy()[0]), features),
                                        c.touching)):
        counts = wp.zeros(3, dtype=wp.int32, device=dev)
        wp.launch(kernel, dims, [sim.model.geometry, c.pairs, struct, poses, counts], device=dev)
        exact, ahead, late = (int(v) for v in counts.numpy())
        out[name] = dict(exact=exact, ahead=ahead, late=late)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bodies", type=float, default=1e3)
    ap.add_argument("--warmup", type=int, default=30, help="steps before counting")
    ap.add_argument("--steps", type=int, default=5, help="steps counted")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    wp.config.quiet = True
    model, state = build(int(args.bodies), args.device)
    sim = Simulator(model, state, reference_speed=REFERENCE_SPEED)
    sim.run(args.warmup)
    geom = model.geometry
    shape = model.body_shape_host
    bound = geom.bound.numpy()[shape]
    features = 2 * int(geom.vert_count.numpy().max())  # vertex entries per pair, at most
    dev = model.device
    vec = lambda a: wp.array(np.ascontiguousarray(a), dtype=wp.vec3d, device=dev)
    quat = lambda a: wp.array(np.ascontiguousarray(a), dtype=wp.quatd, device=dev)
    rows = []
    for _ in range(args.steps):
        x, q, v, w = (a.numpy() for a in (state.x, state.q, state.v, state.w))
        x_pred, q_pred = predicted(x, q, v, w, sim.dt)
        sim.run(1)
        x1, q1 = state.x.numpy(), state.q.numpy()
        need = needed_margin(x_pred, q_pred, x1, q1, bound)
        tp = TwoPoses()
        tp.shape = model.body_shape
        tp.x_pred, tp.q_pred, tp.x_now, tp.q_now = vec(x_pred), quat(q_pred), vec(x1), quat(q1)
        row = dict(need=dict(median=float(np.median(need)), p999=float(np.quantile(need, 0.999)),
                             most=float(need.max())), margins={})
        for label, m in [("own", need * (1.0 + 1e-9))] + [(f"{u:g}", np.full(len(need), u)) for u in UNIFORM]:
            tp.margin = wp.array(m, dtype=wp.float64, device=dev)
            row["margins"][label] = count(sim, tp, features)
        rows.append(row)
    out = dict(device=str(wp.get_device(args.device)), host=platform.node(), bodies=model.n_bodies, dt=sim.dt,
               warmup=args.warmup, steps=args.steps, g_dt2=9.81 * sim.dt**2, per_step=rows)
    print(f"{model.n_bodies} bodies on {out['device']}, dt {sim.dt:.3g} s (g dt² = {out['g_dt2']:.3g} m), "
          f"{args.steps} steps after {args.warmup}")
    print("margin needed per body [m]: median {:.3g}, 99.9 % {:.3g}, most {:.3g} (largest over the steps)".format(
        *(max(r["need"][k] for r in rows) for k in ("median", "p999", "most"))))
    print(f"{'margin':>8s} {'family':>7s} {'exact':>9s} {'widened':>9s} {'ratio':>7s} {'late':>5s}   (medians over steps)")
    for label in rows[0]["margins"]:
        for fam in ("edge", "vertex"):
            e, a, late = (np.median([r["margins"][label][fam][k] for r in rows]) for k in ("exact", "ahead", "late"))
            print(f"{label:>8s} {fam:>7s} {e:9.0f} {a:9.0f} {a / e:7.4f} {late:5.0f}")
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()

"""Cull of the potential-pair list (SPEC §3), run when the sub-contact list is made: a thread per
listed pair (pairs held by an intact bond are not listed: broad_phase.list_slots, ContactHandover)
drops pairs whose bounding spheres are more than the pair's list margin apart (the mean of its
bodies' margins, broad_phase.pair_margin) and pairs split by a face plane with that margin
(separating axis), and queues the rest for the candidate list
(contact_candidates), so that its threads all carry a pair that may touch (full warps on a GPU)."""
import warp as wp

from .accumulate import add_count
from .broad_phase import pair_margin
from .contact import Bodies, History, PairList, SlotList, pair_frames
from .geometry import F0, ShapeGeometry
from .narrow_phase import separated

wp.set_module_options({"enable_backward": False})


@wp.func
def cull_pair(geom: ShapeGeometry, bodies: Bodies, pairs: PairList, slot: int, margins: wp.array(dtype=wp.float64),
              hist_out: History, touching: SlotList):
    hist_out.v_count[slot] = 0
    hist_out.stiff[slot] = F0
    a = slot / pairs.max_per_body
    b = pairs.other[slot]
    sa = bodies.shape[a]
    sb = bodies.shape[b]
    xa = bodies.x[a]
    xb = bodies.x[b]
    margin = pair_margin(margins, a, b)
    if wp.length(xb - xa) > geom.bound[sa] + geom.bound[sb] + margin:
        return
    qa = bodies.q[a]
    qb = bodies.q[b]
    gap = geom.radius[sa] + geom.radius[sb] + margin
    fr = pair_frames(xa, qa, xb, qb)
    if separated(geom, sa, sb, fr.R_ab, fr.t_ab, gap):
        return
    if separated(geom, sb, sa, fr.R_ba, fr.t_ba, gap):
        return
    # the warp's kept pairs with one atomic: H100, 1e6 pour, cull 3.51 -> 3.19 ms per listing
    touching.slot[add_count(touching.n, 0, 1)] = slot


@wp.kernel
def cull_pairs(
    geom: ShapeGeometry,
    bodies: Bodies,
    pairs: PairList,
    listed: SlotList,
    margins: wp.array(dtype=wp.float64),
    hist_out: History,
    touching: SlotList,
    workers: int,
):
    """Listed pairs, `workers` threads each taking every workers-th (see
    contact.vertex_contact_forces). Pairs within their margin of touching are kept (`margins`:
    per body [m], see collision.CollisionPipeline: the lists made from them hold while no point
    of a body moved half its margin).
    Also clears each listed slot's vertex count and stiffness (written again for the pairs it
    keeps; its edge list is empty at every step's start, contact.edge_contact_forces)."""
    k = wp.tid()
    while k < listed.n[0]:
        cull_pair(geom, bodies, pairs, listed.slot[k], margins, hist_out, touching)
        k += workers

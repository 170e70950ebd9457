"""Accumulation of forces and torques into per-body sums, aggregated over a GPU warp.

The contact and bond kernels add each sub-contact's (or bond's) force and torque to both of its
bodies. Neighbouring threads of a warp mostly work for the same pair, so most of a warp's atomics
land on a few bodies. ``add_wrench`` first sums, across the threads of the warp that are active
at the call, the contributions that name the same body (``__match_any_sync``, then shuffles in
lane order), and one thread per body issues the six float64 atomics. On the CPU, where Warp runs
a launch's threads one after another, it is a plain add in thread order, as wp.atomic_add is
there: CPU results are unchanged and reproducible.

``add_count`` does the same for integer counts that reserve places in a queue or range: the
warp's threads with the same index add once, and each gets its place in lane order. The queues
of the vertex screen, of the edge-pair count and planes passes, and of the cull's kept pairs use it
(contact_candidates, pair_cull). It groups the threads that are active at the call: where a warp's
lanes arrive apart (after divergent loops), it adds per lane and places the lanes among other
warps' (see contact_candidates.count_edge_pairs).

The snippets share their grouping code (match, shuffle loop, leader) but not their types or
results; it is kept written out in each, as it ran on the H100, rather than generated from one
template.

The sums are a different association of the same terms than one atomic per thread; on CUDA the
atomics' order already varies run to run (WARP-NOTES.md), so nothing reproducible is lost.
"""
import warp as wp

wp.set_module_options({"enable_backward": False})

_ADD_WRENCH = """
#if defined(__CUDA_ARCH__)
    const unsigned int active = __activemask();
    const unsigned int peers = __match_any_sync(active, body);
    double s[6] = {force.c[0], force.c[1], force.c[2], torque.c[0], torque.c[1], torque.c[2]};
    double acc[6] = {0.0, 0.0, 0.0, 0.0, 0.0, 0.0};
    unsigned int rest = peers;
    while (rest) {
        const int src = __ffs(rest) - 1;
        rest &= rest - 1;
        for (int c = 0; c < 6; ++c)
            acc[c] += __shfl_sync(peers, s[c], src);
    }
    if ((threadIdx.x & 31) == __ffs(peers) - 1) {
        wp::vec_t<3, double>& fb = wp::index(f, body);
        wp::vec_t<3, double>& tb = wp::index(t, body);
        for (int c = 0; c < 3; ++c) {
            atomicAdd(&fb.c[c], acc[c]);
            atomicAdd(&tb.c[c], acc[c + 3]);
        }
    }
#else
    wp::vec_t<3, double>& fb = wp::index(f, body);
    wp::vec_t<3, double>& tb = wp::index(t, body);
    for (int c = 0; c < 3; ++c) {
        fb.c[c] += force.c[c];
        tb.c[c] += torque.c[c];
    }
#endif
"""


@wp.func_native(_ADD_WRENCH)
def add_wrench(f: wp.array(dtype=wp.vec3d), t: wp.array(dtype=wp.vec3d), body: int, force: wp.vec3d,
               torque: wp.vec3d):
    """f[body] += force, t[body] += torque [N, N m], summed over the warp's threads per body first."""
    ...


_ADD_SCALAR = """
#if defined(__CUDA_ARCH__)
    const unsigned int active = __activemask();
    const unsigned int peers = __match_any_sync(active, index);
    double acc = 0.0;
    unsigned int rest = peers;
    while (rest) {
        const int src = __ffs(rest) - 1;
        rest &= rest - 1;
        acc += __shfl_sync(peers, value, src);
    }
    if ((threadIdx.x & 31) == __ffs(peers) - 1)
        atomicAdd(&wp::index(a, index), acc);
#else
    wp::index(a, index) += value;
#endif
"""


@wp.func_native(_ADD_SCALAR)
def add_scalar(a: wp.array(dtype=wp.float64), index: int, value: wp.float64):
    """a[index] += value, summed over the warp's threads per index first."""
    ...


_ADD_COUNT = """
#if defined(__CUDA_ARCH__)
    const unsigned int active = __activemask();
    const unsigned int peers = __match_any_sync(active, index);
    const int lane = threadIdx.x & 31;
    const int leader = __ffs(peers) - 1;
    int before = 0, total = 0;
    unsigned int rest = peers;
    while (rest) {
        const int src = __ffs(rest) - 1;
        rest &= rest - 1;
        const int v = __shfl_sync(peers, value, src);
        if (src < lane)
            before += v;
        total += v;
    }
    int base = 0;
    if (lane == leader && total != 0)
        base = atomicAdd(&wp::index(a, index), total);
    return __shfl_sync(peers, base, leader) + before;
#else
    int& slot = wp::index(a, index);
    const int old = slot;
    slot += value;
    return old;
#endif
"""


@wp.func_native(_ADD_COUNT)
def add_count(a: wp.array(dtype=wp.int32), index: int, value: int) -> int:
    """a[index] += value; returns the value before this thread's share (its place in a range
    reserved there). On CUDA the warp's threads with the same index add once, in lane order; on
    the CPU, a plain add in thread order, as wp.atomic_add is there."""
    ...

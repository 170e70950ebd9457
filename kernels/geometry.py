"""Shape data layout on the device and small geometric `@wp.func`s (float64, body frames).

Shapes are packed struct-of-arrays: shape s owns vertices ``vert[vert_start[s] : +vert_count[s]]``,
faces ``face_*[face_start[s] : +face_count[s]]`` and edges ``edge_*[edge_start[s] : +edge_count[s]]``.
Face and edge arrays hold *local* vertex/face indices of their shape. Everything is in the body
frame of the shape (origin at the centre of mass, principal axes).
"""
import warp as wp

wp.set_module_options({"enable_backward": False})

F0 = wp.constant(wp.float64(0.0))
F1 = wp.constant(wp.float64(1.0))
HALF = wp.constant(wp.float64(0.5))


@wp.struct
class ShapeGeometry:
    """Packed convex base polyhedra P of all shapes (body frame) [m]."""

    radius: wp.array(dtype=wp.float64)  # dilation radius r per shape [m]
    bound: wp.array(dtype=wp.float64)  # bounding radius of the dilated solid about the COM [m]
    vert_start: wp.array(dtype=wp.int32)
    vert_count: wp.array(dtype=wp.int32)
    face_start: wp.array(dtype=wp.int32)
    face_count: wp.array(dtype=wp.int32)
    edge_start: wp.array(dtype=wp.int32)
    edge_count: wp.array(dtype=wp.int32)
    vert: wp.array(dtype=wp.vec3d)  # vertex positions [m]
    face_normal: wp.array(dtype=wp.vec3d)  # outward unit normal
    face_offset: wp.array(dtype=wp.float64)  # n·x = d on the face plane [m]
    face_vstart: wp.array(dtype=wp.int32)  # into face_vidx
    face_vcount: wp.array(dtype=wp.int32)
    face_vidx: wp.array(dtype=wp.int32)  # local vertex indices, counter-clockwise seen from outside
    # per face_vidx slot k: unit inward normal of the face's edge k -> k+1, in the face's plane,
    # and that normal · vertex k [m]
    face_edge_normal: wp.array(dtype=wp.vec3d)
    face_edge_offset: wp.array(dtype=wp.float64)
    edge_v: wp.array(dtype=wp.vec2i)  # local vertex indices of the edge ends
    # per edge: its first end (vertex edge_v[0]) and the vector to its second [m], so the edge-pair
    # count reads an edge of B in one load level (not edge_v, then the two vertices)
    edge_origin: wp.array(dtype=wp.vec3d)
    edge_delta: wp.array(dtype=wp.vec3d)
    # float32 copies for the float32 filters (filter_precision; kernels/planes_float32.py): the vertices,
    # the edges, and each face plane as (n, d) in one 16-byte load
    vert32: wp.array(dtype=wp.vec3f)
    edge_origin32: wp.array(dtype=wp.vec3f)
    edge_delta32: wp.array(dtype=wp.vec3f)
    face_plane32: wp.array(dtype=wp.vec4f)
    edge_f: wp.array(dtype=wp.vec2i)  # local indices of the two adjacent faces
    edge_face_bits: wp.array(dtype=wp.uint64)  # per edge: bits of its two faces (faces < 64)
    # per edge, for each of its two faces (edge_f order): its place k in that face's vertex loop,
    # so face_edge_normal[face_vstart[face] + k] is the edge's inward normal within that face
    edge_face_slot: wp.array(dtype=wp.vec2i)
    vert_edges: wp.array(dtype=wp.uint64)  # per vertex: bit e set for the edges e < 64 ending at it
    vert_dir_start: wp.array(dtype=wp.int32)  # per shape: into vert_dir
    vert_dir: wp.array(dtype=wp.vec3d)  # [vert_dir_start + v V + u]: unit(vertex u - vertex v), zero for u = v
    aabb_center: wp.array(dtype=wp.vec3d)  # body-frame box around P (for large bodies) [m]
    aabb_half: wp.array(dtype=wp.vec3d)


_LOWEST_BIT = """
#if defined(__CUDA_ARCH__)
    return __ffsll((long long)bits) - 1;
#else
    return __builtin_ctzll(bits);
#endif
"""


@wp.func_native(_LOWEST_BIT)
def lowest_bit(bits: wp.uint64) -> int:
    """Index of the lowest set bit of bits (not 0): one instruction pair on a GPU (__ffsll), a
    count of trailing zeros on the CPU."""
    ...


_SET_BITS = """
#if defined(__CUDA_ARCH__)
    return __popcll(bits);
#else
    return __builtin_popcountll(bits);
#endif
"""


@wp.func_native(_SET_BITS)
def set_bits(bits: wp.uint64) -> int:
    """Number of set bits of bits: one instruction on a GPU (__popcll), a popcount on the CPU."""
    ...


@wp.struct
class BitWalk:
    """A walk over the set bits of a uint64, lowest first: index and mask of the current bit,
    rest the bits not yet visited (current included); done when rest is 0."""

    rest: wp.uint64
    mask: wp.uint64
    index: int


@wp.func
def bit_seek(w: BitWalk) -> BitWalk:
    """At the lowest bit of w.rest, found at once (lowest_bit). Stepping the mask one bit at a time
    to the next set bit was 40 % or more of the edge-pair count kernel's instructions on the H100
    (integer ops: 1e4 pile, Nsight Compute, docs/model-notes.md)."""
    out = w
    if out.rest != wp.uint64(0):
        out.index = lowest_bit(out.rest)
        out.mask = wp.uint64(1) << wp.uint64(out.index)
    return out


@wp.func
def bit_walk(bits: wp.uint64) -> BitWalk:
    """At the lowest set bit of bits."""
    w = BitWalk()
    w.rest = bits
    w.mask = wp.uint64(1)
    w.index = 0
    return bit_seek(w)


@wp.func
def bit_walk_next(w: BitWalk) -> BitWalk:
    """At the next set bit."""
    out = w
    out.rest = w.rest & ~w.mask
    return bit_seek(out)


@wp.func
def point_in_face(g: ShapeGeometry, shape: int, face: int, p: wp.vec3d, tol: wp.float64) -> bool:
    """True if p, projected along the face normal, lies in the closed face polygon (tol in m):
    within tol outside every edge line, by the edges' precomputed inward normals (a negative tol:
    at least |tol| inside every edge line)."""
    fi = g.face_start[shape] + face
    vs = g.face_vstart[fi]
    for k in range(g.face_vcount[fi]):
        if wp.dot(p, g.face_edge_normal[vs + k]) - g.face_edge_offset[vs + k] < -tol:
            return False
    return True


@wp.func
def unit(v: wp.vec3d) -> wp.vec3d:
    """v / |v|, zero for v = 0 (as wp.normalize), by one reciprocal and three products. On a GPU a
    float64 division whose numerator is zero takes a slow path (a call of ~90 instructions), and
    body-frame edges and normals have exact zero components: on the H100 (1e4 pile, Nsight
    Compute) that slow path was 21 % of the edge force kernel's instructions and 6 % of the
    vertex one's, from wp.normalize and vector-by-scalar divisions (docs/model-notes.md)."""
    length = wp.length(v)
    if length > F0:
        return v * (F1 / length)
    return wp.vec3d(F0, F0, F0)


@wp.func
def closest_on_segment(p: wp.vec3d, a: wp.vec3d, b: wp.vec3d) -> wp.float64:
    """Parameter t in [0, 1] of the point of segment ab closest to p."""
    e = b - a
    ee = wp.dot(e, e)
    t = F0
    if ee > F0:
        t = wp.clamp(wp.dot(p - a, e) / ee, F0, F1)
    return t


@wp.struct
class SupportMargin:
    """How far a vertex is from being the support point of its shape in a direction n."""

    value: wp.float64  # max over the other vertices u of n·unit(u - v); <= 0 at a support point
    direction: wp.vec3d  # the unit(u - v) attaining it (body frame)


@wp.func
def support_margin(g: ShapeGeometry, shape: int, v: int, n: wp.vec3d) -> SupportMargin:
    """Support margin of vertex v in direction n (body frame), over the precomputed unit
    directions to the other vertices."""
    nv = g.vert_count[shape]
    d0 = g.vert_dir_start[shape] + v * nv
    out = SupportMargin()
    out.value = wp.float64(-1.0)
    out.direction = n
    for k in range(nv):
        if k != v:
            d = g.vert_dir[d0 + k]
            m = wp.dot(n, d)
            if m > out.value:
                out.value = m
                out.direction = d
    return out


@wp.func
def ramp(x: wp.float64) -> wp.float64:
    """0 for x <= 0, 1 for x >= 1, smooth (C1) in between."""
    t = wp.clamp(x, F0, F1)
    return t * t * (wp.float64(3.0) - wp.float64(2.0) * t)


@wp.func
def ramp_slope(x: wp.float64) -> wp.float64:
    """d ramp / dx."""
    t = wp.clamp(x, F0, F1)
    return wp.float64(6.0) * t * (F1 - t)

"""Host-side scene assembly: shapes, materials and bodies, finalised into a device Model/State."""
from __future__ import annotations

import math

import numpy as np
import warp as wp

from .kernels.geometry import ShapeGeometry
from .materials import Material, MaterialTable
from .model import BODY_KINDS, Model, State
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from .shapes import ConvexShape


class BuildError(ValueError):
    """Invalid body or scene input; the message names the body and field."""


def quat_from_matrix(m: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w) of a proper rotation matrix."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(np.asarray(m, dtype=float)).as_quat()


def quat_to_matrix(q) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_quat(np.asarray(q, dtype=float)).as_matrix()


def vertex_edge_bits(s: ConvexShape) -> np.ndarray:
    """Per vertex of s: bit e set for each edge e < 64 that ends at it (uint64)."""
    out = np.zeros(len(s.vertices), dtype=np.uint64)
    for e, (a, b) in enumerate(np.asarray(s.edges)[:64]):
        out[a] |= np.uint64(1) << np.uint64(e)
        out[b] |= np.uint64(1) << np.uint64(e)
    return out


def face_bits(edge_faces: np.ndarray) -> np.ndarray:
    """Per edge: bit f set for each of its two faces f < 64."""
    f = np.asarray(edge_faces, dtype=np.uint64)
    bits = np.zeros(len(f), dtype=np.uint64)
    for col in (0, 1):
        small = f[:, col] < 64
        bits[small] |= np.uint64(1) << f[small, col]
    return bits


def edge_face_slots(s: ConvexShape) -> np.ndarray:
    """Per edge of s, for each of its two faces: the position k in that face's vertex loop of the
    face edge k -> k+1 that is this edge (int32, shape (E, 2))."""
    out = np.zeros((len(s.edges), 2), dtype=np.int32)
    for e, (ends, faces) in enumerate(zip(s.edges, s.edge_faces)):
        for col, f in enumerate(faces):
            loop = list(s.faces[f])
            nxt = loop[1:] + loop[:1]
            out[e, col] = next(k for k, (u, v) in enumerate(zip(loop, nxt)) if {u, v} == set(int(x) for x in ends))
    return out


def pack_shapes(shapes: list[ConvexShape], device) -> ShapeGeometry:
    """Pack host shapes into the device ShapeGeometry struct-of-arrays."""
    g = ShapeGeometry()
    vs, fs, es = [0], [0], [0]
    verts, fn, fd, fvs, fvc, fvi, ev, ef, ve, cen, half = [], [], [], [], [], [], [], [], [], [], []
    fen, feo, vds, vd, efs = [], [], [0], [], []
    for s in shapes:
        verts.append(s.vertices)
        fn.append(s.face_normals)
        fd.append(s.face_offsets)
        for face in s.faces:
            fvs.append(sum(len(x) for x in fvi))
            fvc.append(len(face))
            fvi.append(np.asarray(face, dtype=np.int32))
        for normal, face in zip(s.face_normals, s.faces):
            a = s.vertices[face]
            inward = np.cross(normal, np.roll(a, -1, axis=0) - a)
            inward /= np.linalg.norm(inward, axis=1, keepdims=True)
            fen.append(inward)
            feo.append(np.einsum("ij,ij->i", inward, a))
        rel = s.vertices[None, :, :] - s.vertices[:, None, :]  # [v, u] = vertex u - vertex v
        length = np.linalg.norm(rel, axis=2, keepdims=True)
        vd.append((rel / np.where(length > 0.0, length, 1.0)).reshape(-1, 3))
        vds.append(vds[-1] + len(s.vertices) ** 2)
        ev.append(s.edges)
        ef.append(s.edge_faces)
        efs.append(edge_face_slots(s))
        ve.append(vertex_edge_bits(s))
        lo, hi = s.vertices.min(axis=0), s.vertices.max(axis=0)
        cen.append(0.5 * (lo + hi))
        half.append(0.5 * (hi - lo))
        vs.append(vs[-1] + len(s.vertices))
        fs.append(fs[-1] + len(s.faces))
        es.append(es[-1] + len(s.edges))

    def arr(a, dtype):
        return wp.array(np.ascontiguousarray(a), dtype=dtype, device=device)

    g.radius = arr([s.radius for s in shapes], wp.float64)
    g.bound = arr([s.bounding_radius for s in shapes], wp.float64)
    g.vert_start, g.vert_count = arr(vs[:-1], wp.int32), arr(np.diff(vs), wp.int32)
    g.face_start, g.face_count = arr(fs[:-1], wp.int32), arr(np.diff(fs), wp.int32)
    g.edge_start, g.edge_count = arr(es[:-1], wp.int32), arr(np.diff(es), wp.int32)
    g.vert = arr(np.concatenate(verts), wp.vec3d)
    g.face_normal = arr(np.concatenate(fn), wp.vec3d)
    g.face_offset = arr(np.concatenate(fd), wp.float64)
    g.face_vstart = arr(fvs, wp.int32)
    g.face_vcount = arr(fvc, wp.int32)
    g.face_vidx = arr(np.concatenate(fvi), wp.int32)
    g.face_edge_normal = arr(np.concatenate(fen), wp.vec3d)
    g.face_edge_offset = arr(np.concatenate(feo), wp.float64)
    g.edge_v = arr(np.concatenate(ev).astype(np.int32), wp.vec2i)
    ends = [s.vertices[np.asarray(e, dtype=np.int64).reshape(-1, 2)] for s, e in zip(shapes, ev)]
    g.edge_origin = arr(np.concatenate([e[:, 0] for e in ends]).reshape(-1, 3), wp.vec3d)
    g.edge_delta = arr(np.concatenate([e[:, 1] - e[:, 0] for e in ends]).reshape(-1, 3), wp.vec3d)
    g.vert32 = arr(g.vert.numpy(), wp.vec3f)
    g.edge_origin32 = arr(g.edge_origin.numpy(), wp.vec3f)
    g.edge_delta32 = arr(g.edge_delta.numpy(), wp.vec3f)
    g.face_plane32 = arr(np.concatenate([np.concatenate(fn), np.concatenate(fd)[:, None]], axis=1), wp.vec4f)
    g.edge_f = arr(np.concatenate(ef).astype(np.int32), wp.vec2i)
    g.edge_face_bits = arr(np.concatenate([face_bits(f) for f in ef]), wp.uint64)
    g.edge_face_slot = arr(np.concatenate(efs), wp.vec2i)
    g.vert_edges = arr(np.concatenate(ve), wp.uint64)
    g.vert_dir_start = arr(vds[:-1], wp.int32)
    g.vert_dir = arr(np.concatenate(vd), wp.vec3d)
    g.aabb_center = arr(cen, wp.vec3d)
    g.aabb_half = arr(half, wp.vec3d)
    return g


class ModelBuilder:
    """Collects shapes, materials and bodies; ``finalize(device)`` returns (Model, State)."""

    def __init__(self, gravity=(0.0, 0.0, -9.81)):
        self.gravity = tuple(float(g) for g in gravity)
        self.materials = MaterialTable()
        self.shapes: list[ConvexShape] = []
        self._shape_ids: dict[int, int] = {}
        self.bodies: list[dict] = []

    def add_material(self, material: Material) -> int:
        return self.materials.add(material)

    def add_shape(self, shape: ConvexShape) -> int:
        key = id(shape)
        if key not in self._shape_ids:
            self._shape_ids[key] = len(self.shapes)
            self.shapes.append(shape)
        return self._shape_ids[key]

    def add_body(self, shape: ConvexShape, material: int = 0, position=(0.0, 0.0, 0.0), orientation=(0.0, 0.0, 0.0, 1.0),
                 velocity=(0.0, 0.0, 0.0), angular_velocity=(0.0, 0.0, 0.0), kind: str = "dynamic",
                 name: str | None = None) -> int:
        """Place the shape's input frame at ``position`` with ``orientation`` (x, y, z, w; input ->
        world); the body's COM and principal frame follow from the shape. Velocities are of the
        COM, world frame [m/s, rad/s]. Returns the body index."""
        idx = len(self.bodies)
        name = name or f"body_{idx}"
        if kind not in BODY_KINDS:
            raise BuildError(f"body '{name}': kind='{kind}' must be one of {sorted(BODY_KINDS)}")
        if not 0 <= material < len(self.materials.materials):
            raise BuildError(f"body '{name}': material={material} must be in [0, {len(self.materials.materials) - 1}]")
        for field, val in (("position", position), ("orientation", orientation), ("velocity", velocity),
                           ("angular_velocity", angular_velocity)):
            if not np.all(np.isfinite(np.asarray(val, dtype=float))):
                raise BuildError(f"body '{name}': {field}={val} must be finite")
        qn = np.linalg.norm(orientation)
        if not math.isclose(qn, 1.0, rel_tol=1e-6):
            raise BuildError(f"body '{name}': orientation {orientation} must be a unit quaternion (x, y, z, w)")
        mass = self.materials.materials[material].density * shape.volume
        if not (mass > 0 and math.isfinite(mass)):
            raise BuildError(f"body '{name}': mass={mass} kg must be > 0 (density × volume of shape '{shape.name}')")
        r_in = quat_to_matrix(orientation)
        x = np.asarray(position, dtype=float) + r_in @ shape.com
        q = quat_from_matrix(r_in @ shape.rotation)
        self.bodies.append(dict(shape=self.add_shape(shape), material=material, x=x, q=q,
                                v=np.asarray(velocity, float), w=np.asarray(angular_velocity, float),
                                kind=BODY_KINDS[kind], name=name, mass=mass))
        return idx

    def add_bodies(self, shape, positions, material: int = 0, orientation=(0.0, 0.0, 0.0, 1.0),
                   kind="dynamic", name_prefix: str = "body", shape_index=None, velocities=None,
                   angular_velocities=None) -> np.ndarray:
        """Many bodies at once with add_body's rules, checked once: ``positions`` (n, 3) places
        each body's shape input frame [m] with ``orientation`` (one (4,) quaternion x, y, z, w for
        all, or (n, 4)); ``shape`` is one ConvexShape, or a list of them with ``shape_index`` (n,)
        picking one per body; ``kind`` is one name or one per body; ``velocities`` and
        ``angular_velocities`` (n, 3), world frame [m/s, rad/s], default rest. Returns the body
        indices (n,). ~1-10 µs per body, where add_body costs ~90 µs (1e6-element scenes)."""
        pos = np.asarray(positions, dtype=float).reshape(-1, 3)
        n = len(pos)
        start = len(self.bodies)
        shapes = list(shape) if isinstance(shape, (list, tuple)) else [shape]
        sidx = np.zeros(n, dtype=np.int64) if shape_index is None else np.asarray(shape_index, dtype=np.int64)
        if len(sidx) != n or (n and (sidx.min() < 0 or sidx.max() >= len(shapes))):
            raise BuildError(f"add_bodies: shape_index must have {n} entries in [0, {len(shapes) - 1}]")
        kinds = [kind] * n if isinstance(kind, str) else list(kind)
        if len(kinds) != n:
            raise BuildError(f"add_bodies: {len(kinds)} kinds for {n} positions")
        bad = sorted(set(kinds) - set(BODY_KINDS))
        if bad:
            raise BuildError(f"add_bodies: kind='{bad[0]}' must be one of {sorted(BODY_KINDS)}")
        if not 0 <= material < len(self.materials.materials):
            raise BuildError(f"add_bodies: material={material} must be in [0, {len(self.materials.materials) - 1}]")
        finite = np.isfinite(pos).all(axis=1)
        if not finite.all():
            k = int(np.flatnonzero(~finite)[0])
            raise BuildError(f"body '{name_prefix}_{start + k}': position={pos[k]} must be finite")
        quats = np.asarray(orientation, dtype=float)
        if not np.allclose(np.linalg.norm(quats, axis=-1), 1.0, rtol=1e-6):
            raise BuildError("add_bodies: orientation must be unit quaternions (x, y, z, w)")
        vel = np.zeros((n, 3)) if velocities is None else np.asarray(velocities, dtype=float).reshape(n, 3)
        ang = np.zeros((n, 3)) if angular_velocities is None else np.asarray(angular_velocities, dtype=float).reshape(n, 3)
        if not (np.isfinite(vel).all() and np.isfinite(ang).all()):
            raise BuildError("add_bodies: velocities and angular_velocities must be finite")
        density = self.materials.materials[material].density
        per_shape = []
        for sh in shapes:
            mass = density * sh.volume
            if not (mass > 0 and math.isfinite(mass)):
                raise BuildError(f"add_bodies: mass={mass} kg must be > 0 (density × volume of shape '{sh.name}')")
            per_shape.append((self.add_shape(sh), mass))
        coms = np.array([sh.com for sh in shapes])[sidx]
        rots = np.array([sh.rotation for sh in shapes])[sidx]
        if quats.ndim == 1:
            r_in = np.broadcast_to(quat_to_matrix(quats), (n, 3, 3))
        else:
            r_in = quat_to_matrix(quats.reshape(n, 4))
        x = pos + np.einsum("nij,nj->ni", r_in, coms)
        q = quat_from_matrix(np.einsum("nij,njk->nik", r_in, rots)).reshape(n, 4)
        self.bodies.extend(dict(shape=per_shape[si][0], material=material, x=x[k], q=q[k], v=vel[k], w=ang[k],
                                kind=BODY_KINDS[kinds[k]], name=f"{name_prefix}_{start + k}", mass=per_shape[si][1])
                           for k, si in enumerate(sidx.tolist()))
        return np.arange(start, start + n, dtype=np.int64)

    def finalize(self, device: str = "cpu") -> tuple[Model, State]:
        if not self.bodies:
            raise BuildError("scene has no bodies")
        if not self.materials.materials:
            raise BuildError("scene has no materials")
        b = self.bodies
        shape = np.array([x["shape"] for x in b], dtype=np.int32)
        kind = np.array([x["kind"] for x in b], dtype=np.int32)
        mass = np.array([x["mass"] for x in b])
        dens = np.array([self.materials.materials[x["material"]].density for x in b])
        inertia = np.array([self.shapes[s].inertia_unit for s in shape]) * dens[:, None]
        inv_mass = np.where(kind == 0, 1.0 / mass, 0.0)

        def arr(a, dtype):
            return wp.array(np.ascontiguousarray(a), dtype=dtype, device=device)

        model = Model(
            device=device, geometry=pack_shapes(self.shapes, device), shapes=list(self.shapes),
            body_shape=arr(shape, wp.int32), body_material=arr([x["material"] for x in b], wp.int32),
            body_flags=arr(kind, wp.int32), mass=mass, inv_mass=arr(inv_mass, wp.float64),
            inertia=arr(inertia, wp.vec3d), inertia_host=inertia, body_names=[x["name"] for x in b],
            body_kind=kind, body_shape_host=shape, materials=self.materials, gravity=self.gravity,
            bounds=np.array([self.shapes[s].bounding_radius for s in shape]),
        )
        state = State(
            x=arr([x["x"] for x in b], wp.vec3d), q=arr([x["q"] for x in b], wp.quatd),
            v=arr([x["v"] for x in b], wp.vec3d), w=arr([x["w"] for x in b], wp.vec3d),
            f=wp.zeros(len(b), dtype=wp.vec3d, device=device), t=wp.zeros(len(b), dtype=wp.vec3d, device=device),
        )
        return model, state

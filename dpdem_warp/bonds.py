"""Bonds of the modified RBSM (SPEC §4), host side: creation from shared faces, bond-point
placement, upload, and the BondPhase that the Simulator launches every step.

Usage::

    els = add_sheet(builder, tess, radius, material)                      # dpdem_warp.ice_sheet
    bonds = BondSet.from_sheet(builder, tess, els.body_ids, BondMaterial(...), placement="moment")
    model, state = builder.finalize(device)
    phase = bonds.finalize(model)            # puts bond_adjacency / bond_intact in model.extras
    sim = Simulator(model, state, phases=[phase])
    sim.run(n, callback=phase.drain, every=k) # drain the breakage log between blocks
    phase.log, phase.broken_counts(), phase.broken_per_step(), phase.write_log(path)

Per bond (face between bodies i < j): the face polygon (corners x_1..x_m), its area A, unit
normal n0 (i -> j), centroid c, h_i = n0·(c − x_i), h_j = n0·(x_j − c), L_c = h_i + h_j (Eq. 6).
Per bond point: position (coincident in both bodies at creation; stored in i's frame, j's frame
follows from the creation transform), area share A_k = A/m (Eq. 9), failure state.

Placement:
* ``corners``: the points are the face corners (the paper). For a rectangle this gives the face
  a second moment of area A h²/4 = 3 × the true A h²/12: bending is ~3× too stiff and the
  corner points see 1/3 of the extreme-fibre stress, so the sheet breaks at ~3× the intended
  flexural strength (SPEC §4). Kept to reproduce the paper.
* ``moment``: p_k = c + M (x_k − x̄) with x̄ the mean corner and M the symmetric positive 2×2 map
  (in the face plane) for which the point set reproduces the face's area, centroid and full
  second-moment tensor J: M S M = T with S the corners' covariance and T = J/A, i.e.
  M = S^-½ (S^½ T S^½)^½ S^-½. For a rectangle M = I/√3: the 2×2 Gauss points. Failure is then
  checked with the linear stress field of the points evaluated at the corners (kernels/bond.py),
  so a beam breaks at the load beam theory gives for σ_t.

Damping (not in the paper, SPEC §4): viscous, on the relative velocity of the points, with ratio
ζ of the bond's two-body axial mode (kernels/bond.py). Default ζ = 0.1: an undamped explicit
spring network keeps its element-scale ringing forever (and that noise decides which bond fails
first); because the force acts on relative velocity, a mode of frequency ω is damped with ratio
≈ ζ ω / ω_pair, so the element-scale modes lose 10% of their amplitude per period while the
sheet-scale bending waves that load a structure (ω ≪ ω_pair) are barely touched. The measured
effect on the calibration quantities is in tests/test_bonds.py (test_damping_effect).

Stable time step: per body, a block-Gershgorin bound of the linearised bond stiffness in
mass-normalised coordinates (translation and rotation): ω² ≤ max_i Σ_k k_k (g_ik² + g_ik g_jk),
k_k = D11 A_k / L_c (D11 ≥ D22 bounds the shear springs), g_ik² = 1/m_i + |r_ik|²/I_min,i, r_ik
the lever arm of point k about body i's centre (g = 0 for fixed and kinematic bodies). The limit
is (√(1+4ζ²) − 2ζ)/ω: 1/ω (half the symplectic-Euler limit 2/ω, as for contacts) reduced for
the damping of the highest mode (ratio ≤ 2ζ).
"""
from __future__ import annotations

import csv
import math
from dataclasses import dataclass

import numpy as np
import warp as wp
from scipy.spatial.transform import Rotation

from .kernels import bond as kb
from .kernels.broad_phase import BondAdjacency, ContactHandover
from .launching import launch_loop, loop_workers

PLACEMENTS = ("corners", "moment")
LOG_FIELDS = ("time", "step", "bond", "point", "point_index", "body_i", "body_j", "mode", "x", "y", "z",
              "sigma", "tau", "energy")
MODE_NAMES = {kb.MODE_TENSION: "tension", kb.MODE_SHEAR: "shear"}


class BondError(ValueError):
    """Invalid bond input (material, face geometry, placement); names the bond and field."""


class BondLogOverflow(RuntimeError):
    """More point failures between two drains than the breakage log holds."""


@dataclass(frozen=True)
class BondMaterial:
    """Bond parameters (SI). young E [Pa] and poisson ν set D11, D22 (Eq. 8); sigma_t tensile
    strength [Pa]; cohesion c [Pa]; friction_angle_deg φ; damping_ratio ζ (>= 0)."""

    young: float
    poisson: float
    sigma_t: float
    cohesion: float
    friction_angle_deg: float = 30.0
    damping_ratio: float = 0.1

    @property
    def d11(self) -> float:
        e, nu = self.young, self.poisson
        return e * (1 - nu) / ((1 + nu) * (1 - 2 * nu))

    @property
    def d22(self) -> float:
        return self.young / (2 * (1 + self.poisson))

    @property
    def tan_phi(self) -> float:
        return math.tan(math.radians(self.friction_angle_deg))

    def validate(self) -> None:
        checks = [
            ("young", self.young, self.young > 0, "> 0 Pa"),
            ("poisson", self.poisson, -1.0 < self.poisson < 0.5, "in (-1, 0.5)"),
            ("sigma_t", self.sigma_t, self.sigma_t > 0, "> 0 Pa"),
            ("cohesion", self.cohesion, self.cohesion > 0, "> 0 Pa"),
            ("friction_angle_deg", self.friction_angle_deg, 0 <= self.friction_angle_deg < 90, "in [0, 90)"),
            ("damping_ratio", self.damping_ratio, self.damping_ratio >= 0, ">= 0"),
        ]
        for field, value, ok, allowed in checks:
            if not (ok and math.isfinite(value)):
                raise BondError(f"bond material: {field}={value} must be {allowed}")

    def replace(self, **kw) -> "BondMaterial":
        d = dict(young=self.young, poisson=self.poisson, sigma_t=self.sigma_t, cohesion=self.cohesion,
                 friction_angle_deg=self.friction_angle_deg, damping_ratio=self.damping_ratio)
        d.update(kw)
        return BondMaterial(**d)


def _sqrtm_spd(m):
    """Batched square root of symmetric positive-definite 2×2 matrices (..., 2, 2)."""
    w, v = np.linalg.eigh(m)
    return np.einsum("...ij,...j,...kj->...ik", v, np.sqrt(np.maximum(w, 0.0)), v)


def _face_geometry(xyz):
    """Area vector, area, centroid and second moment J (about the centroid) of planar polygons
    (k, m, 3) by fan triangulation; J = Σ_tri (A_t/12)(a aᵀ + b bᵀ + c cᵀ + s sᵀ)."""
    k, m, _ = xyz.shape
    a0 = xyz[:, :1, :]
    e1 = xyz[:, 1:-1, :] - a0
    e2 = xyz[:, 2:, :] - a0
    tri = 0.5 * np.cross(e1, e2)  # (k, m-2, 3)
    avec = tri.sum(axis=1)
    area = np.linalg.norm(avec, axis=1)
    n = avec / area[:, None]
    ta = np.einsum("ktj,kj->kt", tri, n)  # signed triangle areas
    tc = (a0 + xyz[:, 1:-1, :] + xyz[:, 2:, :]) / 3.0
    cen = np.einsum("kt,ktj->kj", ta, tc) / area[:, None]
    p0 = a0 - cen[:, None, :]
    p1 = xyz[:, 1:-1, :] - cen[:, None, :]
    p2 = xyz[:, 2:, :] - cen[:, None, :]
    p0 = np.broadcast_to(p0, p1.shape)
    s = p0 + p1 + p2
    w = (ta / 12.0)[:, :, None]
    J = np.zeros((k, 3, 3))
    for v in (p0, p1, p2, s):  # Σ_t w_t v vᵀ as batched matrix products
        J += (v * w).transpose(0, 2, 1) @ v
    return n, area, cen, J


def _quat_conj_mul(qa, qb):
    """conj(qa) ⊗ qb for (n, 4) quaternions (x, y, z, w): the rotation R_aᵀ R_b."""
    return (Rotation.from_quat(qa).inv() * Rotation.from_quat(qb)).as_quat()


class BondSet:
    """Host-side bonds between pairs of bodies of a ModelBuilder, each through a planar face polygon.

    body_i, body_j: (n,) body indices; face_ptr (n+1,) and face_xyz (M, 3): corners of bond b's
    face are face_xyz[face_ptr[b]:face_ptr[b+1]] in the world frame [m], in order around the
    face (either orientation), at the bodies' build-time poses. Bonds are stored sorted by
    (min body, max body) with i < j (memory order follows the bodies').
    """

    def __init__(self, builder, body_i, body_j, face_ptr, face_xyz, material: BondMaterial,
                 placement: str = "moment", plane_tol: float = 1e-6):
        material.validate()
        if placement not in PLACEMENTS:
            raise BondError(f"placement={placement!r} must be one of {PLACEMENTS}")
        self.material, self.placement = material, placement
        bi = np.asarray(body_i, dtype=np.int64)
        bj = np.asarray(body_j, dtype=np.int64)
        face_ptr = np.asarray(face_ptr, dtype=np.int64)
        face_xyz = np.asarray(face_xyz, dtype=float)
        n_b = len(bi)
        n_bodies = len(builder.bodies)
        if len(bj) != n_b or len(face_ptr) != n_b + 1:
            raise BondError("body_i, body_j and face_ptr (n+1) must describe the same number of bonds")
        if n_b and (min(bi.min(), bj.min()) < 0 or max(bi.max(), bj.max()) >= n_bodies):
            raise BondError(f"bond bodies must be in [0, {n_bodies - 1}]")
        if (bi == bj).any():
            raise BondError(f"bond {int(np.flatnonzero(bi == bj)[0])} joins a body to itself")
        counts = np.diff(face_ptr)
        if n_b and (counts.min() < 3 or counts.max() > kb.MAX_POINTS):
            b = int(np.flatnonzero((counts < 3) | (counts > kb.MAX_POINTS))[0])
            raise BondError(f"bond {b}: face has {counts[b]} corners; allowed 3..{kb.MAX_POINTS} "
                            "(kernels/bond.py MAX_POINTS)")
        lo, hi = np.minimum(bi, bj), np.maximum(bi, bj)
        order = np.lexsort((hi, lo))
        lo, hi = lo[order], hi[order]
        if n_b > 1 and ((lo[1:] == lo[:-1]) & (hi[1:] == hi[:-1])).any():
            k = int(np.flatnonzero((lo[1:] == lo[:-1]) & (hi[1:] == hi[:-1]))[0])
            raise BondError(f"bodies {lo[k]} and {hi[k]} are joined by two bonds (one face per pair)")
        counts = counts[order]
        ptr = np.concatenate([[0], np.cumsum(counts)])
        src = np.repeat(face_ptr[:-1][order] - ptr[:-1], counts) + np.arange(ptr[-1])
        xyz = face_xyz[src]
        self.i, self.j = lo.astype(np.int32), hi.astype(np.int32)
        self.face_ptr, self.face_xyz = ptr, xyz
        self.n_bodies = n_bodies

        bodies = builder.bodies
        x0 = np.array([b["x"] for b in bodies], dtype=float)
        q0 = np.array([b["q"] for b in bodies], dtype=float)
        kind = np.fromiter((b["kind"] for b in bodies), np.int64, n_bodies)
        mass = np.fromiter((b["mass"] for b in bodies), float, n_bodies)
        self.inv_mass = np.where(kind == 0, 1.0 / mass, 0.0)
        self.body_kind = kind

        P = ptr[-1]
        self.normal = np.zeros((n_b, 3))
        self.area = np.zeros(n_b)
        self.centroid = np.zeros((n_b, 3))
        self.h_i = np.zeros(n_b)
        self.h_j = np.zeros(n_b)
        self.point_world = np.zeros((P, 3))
        self.point_area = np.zeros(P)
        self.corner_world = xyz  # point k of a face belongs to its corner k
        extrap_world = np.zeros((P, 3))
        for m in np.unique(counts):
            bs = np.flatnonzero(counts == m)
            idx = ptr[bs][:, None] + np.arange(m)[None, :]
            X = xyz[idx]  # (k, m, 3)
            n, A, c, J = _face_geometry(X)
            if not (A > 0).all():
                raise BondError(f"bond {int(order[bs[np.argmin(A)]])}: face polygon has zero area")
            xi, xj = x0[self.i[bs]], x0[self.j[bs]]
            sign = np.sign(np.einsum("kj,kj->k", n, xj - xi))
            sign[sign == 0] = 1.0
            n = n * sign[:, None]
            off = np.abs(np.einsum("kmj,kj->km", X - c[:, None, :], n)).max(axis=1)
            bad = off > plane_tol * np.sqrt(A)
            if bad.any():
                b = int(order[bs[np.flatnonzero(bad)[0]]])
                raise BondError(f"bond {b}: face polygon is not planar (a corner is {off[bad][0]:.3g} m off its plane)")
            hi_ = np.einsum("kj,kj->k", n, c - xi)
            hj_ = np.einsum("kj,kj->k", n, xj - c)
            bad = (hi_ <= 0) | (hj_ <= 0)
            if bad.any():
                k = int(np.flatnonzero(bad)[0])
                raise BondError(f"bond {int(order[bs[k]])} (bodies {self.i[bs[k]]}, {self.j[bs[k]]}): the face plane "
                                f"must separate the two centres (h_i={hi_[k]:.3g} m, h_j={hj_[k]:.3g} m)")
            self.normal[bs], self.area[bs], self.centroid[bs] = n, A, c
            self.h_i[bs], self.h_j[bs] = hi_, hj_
            self.point_area[idx] = (A / m)[:, None]
            # face frame (u, v) and 2-D corner coordinates about the centroid
            u = X[:, 1, :] - X[:, 0, :]
            u -= np.einsum("kj,kj->k", u, n)[:, None] * n
            u /= np.linalg.norm(u, axis=1)[:, None]
            v = np.cross(n, u)
            UV = np.stack([u, v], axis=2)  # (k, 3, 2)
            y = (X - c[:, None, :]) @ UV  # (k, m, 2)
            T = (UV.transpose(0, 2, 1) @ J @ UV) / A[:, None, None]  # J/A in the plane
            if placement == "corners":
                self.point_world[idx] = X
            else:
                ybar = y.mean(axis=1)
                dy = y - ybar[:, None, :]
                S = dy.transpose(0, 2, 1) @ dy / m
                Sh = _sqrtm_spd(S)
                Shi = np.linalg.inv(Sh)
                M = Shi @ _sqrtm_spd(Sh @ T @ Sh) @ Shi
                pts2 = dy @ M.transpose(0, 2, 1)
                self.point_world[idx] = c[:, None, :] + pts2 @ UV.transpose(0, 2, 1)
            e2 = y @ np.linalg.inv(A[:, None, None] * T).transpose(0, 2, 1)
            extrap_world[idx] = e2 @ UV.transpose(0, 2, 1)
        self.lc = self.h_i + self.h_j
        self.pstart = ptr.astype(np.int32)
        self.point_bond = np.repeat(np.arange(n_b), counts).astype(np.int32)

        # body frames at creation
        Ri = Rotation.from_quat(q0[self.i]) if n_b else None
        Rj = Rotation.from_quat(q0[self.j]) if n_b else None
        if n_b:
            pb = self.point_bond
            self.normal_body = Ri.apply(self.normal, inverse=True)
            Rpi = Rotation.from_quat(q0[self.i[pb]])
            Rpj = Rotation.from_quat(q0[self.j[pb]])
            self.point_body = Rpi.apply(self.point_world - x0[self.i[pb]], inverse=True)
            self.point_body_j = Rpj.apply(self.point_world - x0[self.j[pb]], inverse=True)
            self.extrap_body = Rpi.apply(extrap_world, inverse=True)
            self.q_ji = _quat_conj_mul(q0[self.j], q0[self.i])
            self.t_ji = Rj.apply(x0[self.i] - x0[self.j], inverse=True)
        else:
            self.normal_body = np.zeros((0, 3))
            self.point_body = self.point_body_j = self.extrap_body = np.zeros((0, 3))
            self.q_ji, self.t_ji = np.zeros((0, 4)), np.zeros((0, 3))
        inv_sum = self.inv_mass[self.i] + self.inv_mass[self.j]
        m_star = np.divide(1.0, inv_sum, out=np.zeros(n_b), where=inv_sum > 0)
        self.damp = 2.0 * material.damping_ratio * np.sqrt(m_star / (self.lc * self.area))

    # ------------------------------------------------------------------ constructors

    @classmethod
    def from_sheet(cls, builder, tess, body_ids, material: BondMaterial, placement: str = "moment") -> "BondSet":
        """One bond per shared edge of a SheetTessellation: the face is the shared segment
        extruded over the sheet thickness (a rectangle). body_ids[c]: body of cell c (e.g.
        ``add_sheet(...).body_ids``)."""
        body_ids = np.asarray(getattr(body_ids, "body_ids", body_ids), dtype=np.int64)
        e = np.asarray(tess.shared_edges, dtype=np.int64)
        seg = np.asarray(tess.shared_segments, dtype=float)  # (n, 2, 2)
        n = len(e)
        z0, z1 = tess.z_bottom, tess.z_bottom + tess.thickness
        a, b = seg[:, 0, :], seg[:, 1, :]
        corners = np.stack([np.column_stack([a, np.full(n, z0)]), np.column_stack([b, np.full(n, z0)]),
                            np.column_stack([b, np.full(n, z1)]), np.column_stack([a, np.full(n, z1)])], axis=1)
        return cls(builder, body_ids[e[:, 0]], body_ids[e[:, 1]], np.arange(0, 4 * n + 1, 4),
                   corners.reshape(-1, 3), material, placement)

    @classmethod
    def from_faces(cls, builder, pairs, polygons, material: BondMaterial, placement: str = "moment") -> "BondSet":
        """Bonds from explicit (i, j) pairs and their face polygons (list of (m, 3) world arrays)."""
        pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
        counts = [len(p) for p in polygons]
        ptr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        xyz = np.concatenate([np.asarray(p, dtype=float) for p in polygons]) if len(polygons) else np.zeros((0, 3))
        return cls(builder, pairs[:, 0], pairs[:, 1], ptr, xyz, material, placement)

    # ------------------------------------------------------------------ properties

    @property
    def n_bonds(self) -> int:
        return len(self.i)

    @property
    def n_points(self) -> int:
        return int(self.pstart[-1]) if len(self.pstart) else 0

    @property
    def stiffness_normal(self) -> np.ndarray:
        """Normal stiffness of each bond, k = D11 A / L_c [N/m] (the points' sum)."""
        return self.material.d11 * self.area / self.lc

    def adjacency_host(self):
        """CSR of bonds per body: (start, count, other, bond) numpy arrays."""
        nb = self.n_bodies
        body = np.concatenate([self.i, self.j])
        other = np.concatenate([self.j, self.i])
        bond = np.concatenate([np.arange(self.n_bonds)] * 2)
        o = np.lexsort((other, body))
        count = np.bincount(body, minlength=nb)
        start = np.concatenate([[0], np.cumsum(count)[:-1]])
        return start.astype(np.int32), count.astype(np.int32), other[o].astype(np.int32), bond[o].astype(np.int32)

    def omega_bound(self, mass, inertia, kind) -> np.ndarray:
        """Per-body bound of the highest bond frequency squared [1/s²] (see module docstring)."""
        nb = len(mass)
        dyn = kind == 0
        inv_m = np.where(dyn, 1.0 / mass, 0.0)
        i_min = np.where(dyn, inertia.min(axis=1), np.inf)
        pb = self.point_bond
        bi, bj = self.i[pb], self.j[pb]
        k = self.material.d11 * self.point_area / self.lc[pb]
        gi = np.sqrt(inv_m[bi] + np.einsum("kj,kj->k", self.point_body, self.point_body) / i_min[bi])
        gj = np.sqrt(inv_m[bj] + np.einsum("kj,kj->k", self.point_body_j, self.point_body_j) / i_min[bj])
        lam = np.bincount(bi, k * (gi * gi + gi * gj), minlength=nb) + np.bincount(bj, k * (gj * gj + gi * gj), minlength=nb)
        return np.where(dyn, lam, 0.0)

    def time_step_limit(self, mass, inertia, kind) -> float:
        lam = self.omega_bound(mass, inertia, kind)
        if not (lam > 0).any():
            return math.inf
        z = 2.0 * self.material.damping_ratio
        return float((math.sqrt(1.0 + z * z) - z) / math.sqrt(lam.max()))

    def finalize(self, model, log_capacity: int | None = None, precision: str = kb.DEFAULT_PRECISION) -> "BondPhase":
        """Upload to the model's device, put ``bond_adjacency`` and ``bond_intact`` into
        model.extras (before the Simulator is built) and return the BondPhase.

        log_capacity: breakage-log entries the device holds between two drains (default
        min(n_points, 2^20)); more failures than that between drains raise BondLogOverflow.
        precision: the bond kernel's per-point arithmetic, 'mixed' (the default: float32 after
        the bond's relative transform was formed in float64, so the rigid-motion strain of
        float64 and 6e-8 (CPU) to 1.3e-7 (H200) relative error on a strain, at half the GPU time,
        benchmarks/bench_precision.py) or 'float64'."""
        if precision not in kb.PRECISIONS:
            raise BondError(f"precision={precision!r} must be one of {kb.PRECISIONS}")
        if model.n_bodies != self.n_bodies:
            raise BondError(f"model has {model.n_bodies} bodies, the bonds were built for {self.n_bodies}")
        if "bond_adjacency" in model.extras:
            raise BondError("model.extras already holds bonds (one BondSet per model)")
        return BondPhase(self, model, log_capacity, precision)


class BondPhase:
    """Device bonds of one model: force, damping and failure each step (``apply``), the stable time
    step (``time_step_limit``), checkpoint arrays, the breakage log and broken counts."""

    def __init__(self, bonds: BondSet, model, log_capacity: int | None = None, precision: str = kb.DEFAULT_PRECISION):
        self.bonds, self.model = bonds, model
        dev = model.device
        self.device = dev
        mat = bonds.material
        n_b, P = bonds.n_bonds, bonds.n_points

        def arr(a, dtype, n=None):
            a = np.ascontiguousarray(a)
            if len(a) == 0:  # keep a valid pointer for empty sets
                a = np.zeros((1,) + a.shape[1:], dtype=a.dtype)
            return wp.array(a, dtype=dtype, device=dev)

        A = kb.BondArrays()
        A.body = arr(np.column_stack([bonds.i, bonds.j]).astype(np.int32), wp.vec2i)
        A.q_ji = arr(bonds.q_ji, wp.quatd)
        A.t_ji = arr(bonds.t_ji, wp.vec3d)
        A.normal = arr(bonds.normal_body.astype(np.float32), wp.vec3f)
        A.inv_lc = arr((1.0 / bonds.lc).astype(np.float32), wp.float32)
        A.damp = arr(bonds.damp.astype(np.float32), wp.float32)
        A.pstart = wp.array(bonds.pstart, dtype=wp.int32, device=dev)
        counts = np.diff(bonds.pstart)
        A.mask = arr(((1 << counts) - 1).astype(np.int32), wp.int32)
        A.intact = arr(counts.astype(np.int32), wp.int32)
        A.point = arr(bonds.point_body.astype(np.float32), wp.vec3f)
        A.area = arr(bonds.point_area.astype(np.float32), wp.float32)
        moment = bonds.placement == "moment"
        A.extrap = arr(bonds.extrap_body.astype(np.float32) if moment else np.zeros((1, 3), np.float32), wp.vec3f)
        A.point_state = arr(np.zeros(P, np.int32), wp.int32)
        self.arrays = A
        self.n_bonds, self.n_points = n_b, P

        law = kb.BondLaw()
        law.d11, law.d22 = mat.d11, mat.d22
        law.sqrt_d11, law.sqrt_d22 = math.sqrt(mat.d11), math.sqrt(mat.d22)
        law.sigma_t, law.cohesion, law.tan_phi = mat.sigma_t, mat.cohesion, mat.tan_phi
        law.damped = int(mat.damping_ratio > 0)
        self.law = law
        self.precision = precision
        mixed = precision == "mixed"
        self.kernel = kb.BOND_KERNELS[(moment, False, mixed)]
        self.probe_kernel = kb.BOND_KERNELS[(moment, True, mixed)]
        # one thread per bond on a GPU: the 1e6 sheet ran 3.39e8 el-steps/s so (5f5be79, H200) and
        # 2.96e8 with 8 blocks per SM looping over the bonds (together with the deferred vertex
        # search of f306ba7, since reverted: benchmarks/results/h200_0646957_vs_5f5be79.json)
        self.workers = loop_workers(dev, n_b)

        cap = int(log_capacity) if log_capacity is not None else max(1, min(P, 1 << 20))
        if cap < 1:
            raise BondError(f"log_capacity={log_capacity} must be >= 1")
        self.log_capacity = cap
        L = kb.BreakLog()
        L.capacity = cap
        L.count = wp.zeros(1, dtype=wp.int32, device=dev)
        L.totals = wp.zeros(kb.N_TOT, dtype=wp.int32, device=dev)
        L.step = wp.zeros(cap, dtype=wp.int32, device=dev)
        L.bond = wp.zeros(cap, dtype=wp.int32, device=dev)
        L.point = wp.zeros(cap, dtype=wp.int32, device=dev)
        L.mode = wp.zeros(cap, dtype=wp.int32, device=dev)
        L.pos = wp.zeros(cap, dtype=wp.vec3d, device=dev)
        L.sigma = wp.zeros(cap, dtype=wp.float64, device=dev)
        L.tau = wp.zeros(cap, dtype=wp.float64, device=dev)
        L.energy = wp.zeros(cap, dtype=wp.float64, device=dev)
        self.breaklog = L
        self.diag_off = self._diag()  # a placeholder: the step's kernel writes no diagnostics

        start, count, other, bond = bonds.adjacency_host()
        adj = BondAdjacency()
        adj.start, adj.count = arr(start, wp.int32), arr(count, wp.int32)
        adj.other, adj.bond = arr(other, wp.int32), arr(bond, wp.int32)
        self.adjacency = adj
        model.extras["bond_adjacency"] = adj
        model.extras["bond_intact"] = A.intact
        model.extras["bonds"] = self

        self.dt_limit = bonds.time_step_limit(model.mass, model.inertia_host, model.body_kind)
        self.dt = None
        self._entries: list[dict] = []
        self._dummy_step = wp.zeros(1, dtype=wp.int32, device=dev)

    def _diag(self, n_points: int = 1, n_bonds: int = 1) -> kb.BondDiag:
        d = kb.BondDiag()
        dev = self.device
        d.sigma = wp.zeros(n_points, dtype=wp.float64, device=dev)
        d.tau = wp.zeros(n_points, dtype=wp.vec3d, device=dev)
        d.strain = wp.zeros(n_points, dtype=wp.vec2d, device=dev)
        d.force = wp.zeros(n_points, dtype=wp.vec3d, device=dev)
        d.pos = wp.zeros(n_points, dtype=wp.vec3d, device=dev)
        d.sigma_f = wp.zeros(n_points, dtype=wp.float64, device=dev)
        d.tau_f = wp.zeros(n_points, dtype=wp.float64, device=dev)
        d.energy = wp.zeros(n_points, dtype=wp.float64, device=dev)
        d.normal = wp.zeros(n_bonds, dtype=wp.vec3d, device=dev)
        return d

    # ------------------------------------------------------------------ Simulator phase interface

    def apply(self, sim) -> None:
        """Add this step's bond forces and check failure (launch only: capturable)."""
        self.dt = sim.dt
        if self.n_bonds == 0:
            return
        launch_loop(self.kernel, self.n_bonds, [sim.bodies, self.arrays, self.law, self.breaklog, sim.step_counter,
                                                self.diag_off, sim.collision.handover], self.device, self.workers)

    def time_step_limit(self, sim=None) -> float:
        """Stable time step of the bond springs [s] (module docstring)."""
        return self.dt_limit

    def checkpoint_arrays(self) -> dict:
        A, L = self.arrays, self.breaklog
        out = {"bonds/mask": A.mask, "bonds/intact": A.intact, "bonds/point_state": A.point_state,
               "log/count": L.count, "log/totals": L.totals}
        for name in ("step", "bond", "point", "mode", "pos", "sigma", "tau", "energy"):
            out[f"log/{name}"] = getattr(L, name)
        return out

    # ------------------------------------------------------------------ breakage log

    def _overflow_message(self, count: int) -> str:
        return (f"breakage log overflow: {count} bond-point failures since the last drain, but "
                f"log_capacity={self.log_capacity}; raise log_capacity (BondSet.finalize(model, log_capacity=...)) "
                "or drain more often (Simulator.run(..., callback=phase.drain, every=...))")

    def check(self, sim=None) -> None:
        """Raise BondLogOverflow if the device log overflowed since the last drain (no drain)."""
        count = int(self.breaklog.count.numpy()[0])
        if count > self.log_capacity:
            raise BondLogOverflow(self._overflow_message(count))

    def drain(self, sim=None) -> dict:
        """Move the device log entries to the host log and reset the device counter; returns the
        new entries (dict of arrays, LOG_FIELDS). Call between blocks of steps (e.g. as the
        Simulator.run callback); raises BondLogOverflow if entries were lost."""
        L = self.breaklog
        count = int(L.count.numpy()[0])
        if count > self.log_capacity:
            raise BondLogOverflow(self._overflow_message(count))
        if count == 0:
            return self._empty_entries()
        step = L.step.numpy()[:count]
        bond = L.bond.numpy()[:count]
        point = L.point.numpy()[:count]
        o = np.lexsort((point, bond, step))
        pos = L.pos.numpy()[:count][o]
        dt = self.dt if self.dt is not None else (sim.dt if sim is not None else float("nan"))
        e = dict(step=step[o], bond=bond[o], point=point[o])
        e["time"] = e["step"] * dt
        e["point_index"] = self.bonds.pstart[e["bond"]] + e["point"]
        e["body_i"], e["body_j"] = self.bonds.i[e["bond"]], self.bonds.j[e["bond"]]
        e["mode"] = L.mode.numpy()[:count][o]
        e["x"], e["y"], e["z"] = pos[:, 0], pos[:, 1], pos[:, 2]
        e["sigma"] = L.sigma.numpy()[:count][o]
        e["tau"] = L.tau.numpy()[:count][o]
        e["energy"] = L.energy.numpy()[:count][o]
        L.count.zero_()
        self._entries.append(e)
        return e

    def _empty_entries(self) -> dict:
        e = {k: np.zeros(0) for k in LOG_FIELDS}
        for k in ("step", "bond", "point", "point_index", "body_i", "body_j", "mode"):
            e[k] = np.zeros(0, dtype=np.int64)
        return e

    @property
    def log(self) -> dict:
        """Every drained entry (dict of arrays, LOG_FIELDS; mode 1 tension, 2 shear)."""
        if not self._entries:
            return self._empty_entries()
        return {k: np.concatenate([e[k] for e in self._entries]) for k in LOG_FIELDS}

    def write_log(self, path) -> None:
        """Write the drained breakage log as CSV (mode as 'tension' / 'shear')."""
        lg = self.log
        with open(path, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(LOG_FIELDS)
            for r in range(len(lg["step"])):
                w.writerow([MODE_NAMES.get(int(lg[k][r]), lg[k][r]) if k == "mode" else lg[k][r] for k in LOG_FIELDS])

    def broken_counts(self) -> dict:
        """Cumulative broken points and fully broken bonds (device counters; a sync)."""
        t = self.breaklog.totals.numpy()
        return {"points": int(t[kb.TOT_POINTS]), "bonds": int(t[kb.TOT_BONDS]),
                "intact_bonds": int(self.n_bonds - t[kb.TOT_BONDS])}

    def broken_per_step(self) -> tuple[np.ndarray, np.ndarray]:
        """(steps, number of points broken in that step) from the drained log."""
        s = self.log["step"]
        if len(s) == 0:
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
        return np.unique(s, return_counts=True)

    def intact(self) -> np.ndarray:
        """Intact points per bond (host copy)."""
        return self.arrays.intact.numpy()[: self.n_bonds].copy()

    # ------------------------------------------------------------------ probes

    def _probe_launch(self, state):
        """Run the kernel with diagnostics on, nothing failing and the forces going to scratch
        arrays; returns the (cached, device) BondDiag and the scratch Bodies."""
        from .kernels.contact import Bodies, SlotList

        if getattr(self, "_probe_cache", None) is None:
            P, nb = max(self.n_points, 1), max(self.n_bonds, 1)
            d = self._diag(P, nb)
            bodies = Bodies()
            m = self.model
            bodies.shape, bodies.material, bodies.inv_mass, bodies.flags = (m.body_shape, m.body_material, m.inv_mass,
                                                                            m.body_flags)
            bodies.f = wp.zeros(m.n_bodies, dtype=wp.vec3d, device=self.device)
            bodies.t = wp.zeros(m.n_bodies, dtype=wp.vec3d, device=self.device)
            law = kb.BondLaw()
            for k in ("d11", "d22", "sqrt_d11", "sqrt_d22", "tan_phi", "damped"):
                setattr(law, k, getattr(self.law, k))
            law.sigma_t = math.inf  # the failure check computes sigma_f / tau_f, but nothing can fail
            law.cohesion = math.inf
            log = kb.BreakLog()
            log.capacity = 0
            log.count = wp.zeros(1, dtype=wp.int32, device=self.device)
            log.totals = wp.zeros(kb.N_TOT, dtype=wp.int32, device=self.device)
            for k in ("step", "bond", "point", "mode", "pos", "sigma", "tau", "energy"):
                setattr(log, k, getattr(self.breaklog, k))
            handover = ContactHandover()  # nothing fails in a probe: no pair to hand over
            handover.bond_slot = wp.full(nb, -1, dtype=wp.int32, device=self.device)
            handover.listed = SlotList()
            handover.listed.slot = wp.zeros(1, dtype=wp.int32, device=self.device)
            handover.listed.n = wp.zeros(1, dtype=wp.int32, device=self.device)
            self._probe_cache = (d, bodies, law, log, handover)
        d, bodies, law, log, handover = self._probe_cache
        bodies.x, bodies.q, bodies.v, bodies.w = state.x, state.q, state.v, state.w
        for k in ("sigma", "tau", "strain", "force", "pos", "sigma_f", "tau_f", "energy", "normal"):
            getattr(d, k).zero_()  # broken points are not written
        bodies.f.zero_()
        bodies.t.zero_()
        if self.n_bonds:
            launch_loop(self.probe_kernel, self.n_bonds, [bodies, self.arrays, law, log, self._dummy_step, d, handover],
                        self.device, self.workers)
        return d, bodies

    def probe(self, state) -> dict:
        """Per-point bond state for ``state`` without changing it (no failure, no forces added):
        sigma, tau (vectors), strain (ε_n, ε_t), force on i (damping included), pos (world),
        sigma_f / tau_f (the values the failure check would use), energy; per bond: normal
        (bisector); per body: body_force, body_torque (the bonds' sum). Broken points read 0."""
        d, bodies = self._probe_launch(state)
        # copies: on the CPU .numpy() is a view of the cached device arrays
        out = {k: getattr(d, k).numpy()[: self.n_points].copy() for k in
               ("sigma", "tau", "strain", "force", "pos", "sigma_f", "tau_f", "energy")}
        out["normal"] = d.normal.numpy()[: self.n_bonds].copy()
        out["body_force"], out["body_torque"] = bodies.f.numpy().copy(), bodies.t.numpy().copy()
        return out

    def elastic_energy(self, state) -> float:
        """Elastic energy stored in the intact bond points [J] (reduced on the device)."""
        if self.n_bonds == 0:
            return 0.0
        d, _ = self._probe_launch(state)
        return float(wp.utils.array_sum(d.energy))

"""Bond forces, damping and failure of the modified RBSM (SPEC §4), plus the small load and
relaxation kernels of the virtual material tests (dpdem_warp.calibration).

One thread per bond (shared face) at a time (bond_force_kernel). It reads both body poses once,
forms the relative transform of body j to body i, and works in body i's frame:

* ``q_rel = q_i⁻¹ q_j q_ji`` (identity at creation), ``δ = R_iᵀ(x_j − x_i) + R_iᵀ R_j t_ji``
  (zero at creation); point k (body-i frame position p_k) then has the relative displacement
  ``d_k = p_j − p_i = δ + (R_rel − I) p_k``, evaluated as ``δ + 2w (v×p) + 2 v×(v×p)`` from the
  quaternion (v, w) so that no difference of nearly equal rotated positions is ever formed;
* bisector normal ``n = unit(n_i + R_rel n_i)`` (Eq. 5: the normal carried by i and the negated
  normal carried by j, ``−(−R_rel n_i)``, both in i's frame);
* ``ε_n = d·n / L_c``, ``ε_t = |d − (d·n)n| / L_c`` (Eq. 5, 7), ``σ = D11 ε_n``, ``τ⃗ = D22 ε_t t``
  (Eq. 8), force on i at p_i ``A_k(σ n + τ⃗)`` (Eq. 9), the opposite on j at p_j = p_i + d_k;
  moments about the centres of mass. Tension is positive (SPEC §1).
* damping (not in the paper): ``A_k γ (√D11 v_n n + √D22 v_t)`` on i with v the velocity of the
  point as carried by j minus as carried by i, ``γ = 2ζ sqrt(m*/(L_c A))``: with the point shares
  ``A_k`` summing to A this is ``2ζ sqrt(k m*)`` on the bond's axial (and shear) mode, so ζ is the
  damping ratio of the two-body pair.

The points' forces and moments are summed in registers, then added to both bodies by atomics
(summed over the warp per body first, accumulate.add_wrench). Failure is checked after the force
(a point that fails this step stops carrying force from the next step): tension ``σ_f > σ_t``,
else shear ``τ_f > c + max(−σ_f, 0) tan φ``. With ``extrapolate`` (the ``moment`` placement)
and every point of the face intact, (σ_f, τ⃗_f) at point k is the area-weighted least-squares
linear field of the points' (σ, τ⃗), evaluated at face corner k:
``σ_f = σ̄ + e_k·Σ A_l σ_l (p_l − c)`` with the per-point geometric vector ``e_k = J⁺ (x_k − c)``
(J the face's second moment), likewise for τ⃗. Once a face has lost a point
the remaining points are checked at their own position. Each failure is appended to a
fixed-capacity log (atomic slot counter; the host raises if the counter passed the capacity).

Precision (SPEC §7): poses and the creation transform (q_ji, t_ji) are float64, so a rigid motion
gives strains at the 1e-16 level; the per-point geometric constants (p_k, A_k, n_i, 1/L_c, γ,
e_k) are float32. An error of 1e-7 relative in those moves a point or scales a stiffness by 1e-7
but cannot create a strain at rest (d_k is exactly zero when q_rel = 1 and δ = 0). The per-point
work (d_k, stresses, forces, the corner field) runs in float64 or, with ``mixed``, in float32
after q_rel and δ were formed in float64: it multiplies those small relative quantities, so it
keeps float64's rigid-motion strain and adds a relative error of ~1e-7 to a strain
(benchmarks/bench_precision.py, tests/test_bonds.py::test_mixed_precision_matches_float64), at
127 registers instead of 216 for the moment kernel (ptxas sm_90).
"""
import warp as wp

from .accumulate import add_wrench
from .broad_phase import ContactHandover
from .contact import FLAG_DYNAMIC, Bodies
from .geometry import F0, F1, HALF

wp.set_module_options({"enable_backward": False})

MAX_POINTS = 8  # bond points per face (the per-bond intact set is a bit mask)

MODE_TENSION = 1
MODE_SHEAR = 2
TOT_POINTS = 0  # BreakLog.totals slots: points broken since the start
TOT_BONDS = 1  # bonds fully broken since the start
N_TOT = 2


@wp.struct
class BondArrays:
    """Struct-of-arrays bond data. Per bond b: bodies (i, j), the creation transform from i's frame
    to j's frame (p_j = R_ji p_i + t_ji), the face normal n0 (i -> j) in i's frame, 1/L_c, the
    damping factor γ, the points pstart[b] .. pstart[b+1]-1, the intact-point mask and count.
    Per point: position in i's frame, area share, corner-extrapolation vector, failure state."""

    body: wp.array(dtype=wp.vec2i)
    q_ji: wp.array(dtype=wp.quatd)
    t_ji: wp.array(dtype=wp.vec3d)  # [m]
    normal: wp.array(dtype=wp.vec3f)
    inv_lc: wp.array(dtype=wp.float32)  # 1 / L_c [1/m]
    damp: wp.array(dtype=wp.float32)  # γ = 2ζ sqrt(m*/(L_c A)) [kg^0.5 m^-1.5]
    pstart: wp.array(dtype=wp.int32)  # n_bonds + 1
    mask: wp.array(dtype=wp.int32)  # bit k set: point pstart[b] + k intact
    intact: wp.array(dtype=wp.int32)  # number of intact points (the contact kernel reads it)
    point: wp.array(dtype=wp.vec3f)  # [m], body-i frame
    area: wp.array(dtype=wp.float32)  # A_k [m^2]
    extrap: wp.array(dtype=wp.vec3f)  # e_k [1/m^3], body-i frame (moment placement only)
    point_state: wp.array(dtype=wp.int32)  # 0 intact, MODE_TENSION, MODE_SHEAR (written once)


@wp.struct
class BondLaw:
    """Material constants of the bond set and switches of the kernel."""

    d11: wp.float64  # E(1-ν)/((1+ν)(1-2ν)) [Pa]
    d22: wp.float64  # E/(2(1+ν)) [Pa]
    sqrt_d11: wp.float64
    sqrt_d22: wp.float64
    sigma_t: wp.float64  # tensile strength [Pa]
    cohesion: wp.float64  # c [Pa]
    tan_phi: wp.float64  # tan of the internal friction angle
    damped: int  # 1: bond damping on (ζ > 0)


@wp.struct
class BreakLog:
    """Fixed-capacity device log of point failures (one entry per point, in claim order)."""

    capacity: int
    count: wp.array(dtype=wp.int32)  # [1] entries claimed since the last drain (may pass the capacity)
    totals: wp.array(dtype=wp.int32)  # [N_TOT] cumulative counts, see TOT_*
    step: wp.array(dtype=wp.int32)
    bond: wp.array(dtype=wp.int32)
    point: wp.array(dtype=wp.int32)  # local index of the point in its bond
    mode: wp.array(dtype=wp.int32)
    pos: wp.array(dtype=wp.vec3d)  # world position of the point (as carried by i) [m]
    sigma: wp.array(dtype=wp.float64)  # normal stress checked (σ_f) [Pa]
    tau: wp.array(dtype=wp.float64)  # shear stress checked (τ_f) [Pa]
    energy: wp.array(dtype=wp.float64)  # elastic energy released by the point [J]


@wp.struct
class BondDiag:
    """Per-point output of the probe kernel (bond_force_kernel with diagnostics), world frame.
    Points that are broken are not written."""

    sigma: wp.array(dtype=wp.float64)  # σ at the point [Pa]
    tau: wp.array(dtype=wp.vec3d)  # τ⃗ at the point [Pa]
    strain: wp.array(dtype=wp.vec2d)  # (ε_n, ε_t)
    force: wp.array(dtype=wp.vec3d)  # force on body i at the point, damping included [N]
    pos: wp.array(dtype=wp.vec3d)  # point as carried by i [m]
    sigma_f: wp.array(dtype=wp.float64)  # σ_f checked for failure [Pa]
    tau_f: wp.array(dtype=wp.float64)  # τ_f checked for failure [Pa]
    energy: wp.array(dtype=wp.float64)  # elastic energy ½ A_k L_c (σ²/D11 + τ²/D22) [J]
    normal: wp.array(dtype=wp.vec3d)  # per bond: bisector normal [-]


PRECISIONS = ("float64", "mixed")  # the per-point arithmetic of the bond kernel (module docstring)
# The default: 1e6-element sheet, the mixed bond kernel took 0.47 ms against 0.93 (H200) and the
# whole bonded step 1.97 ms against 2.44 (H100), for a strain error of 1.3e-7 relative and
# float64's rigid-motion strain (benchmarks/results/h200_abb6af0_vs_08ad50f.json,
# h100_d367c29_vs_abb6af0.json, h200_bond_precision.json)
DEFAULT_PRECISION = "mixed"


def point_law(mixed: bool):
    """Eq. 5, 7, 8 at one point, in float32 (``mixed``) or float64: returns d = δ + (R_rel − I) p
    (from the quaternion's vector part qv and 2w), σ = D11 d·n/L_c, τ⃗ = D22 (d − (d·n) n)/L_c."""
    S = wp.float32 if mixed else wp.float64
    V = wp.vec3f if mixed else wp.vec3d

    @wp.func(name="point_stress_" + ("mixed" if mixed else "float64"))
    def point_stress(d11: S, d22: S, p: V, delta: V, qv: V, qw2: S, nb: V, inv_lc: S):
        c1 = wp.cross(qv, p)
        d = delta + qw2 * c1 + S(2.0) * wp.cross(qv, c1)
        dn = wp.dot(d, nb)
        return d, d11 * dn * inv_lc, (d22 * inv_lc) * (d - dn * nb)

    return point_stress


POINT_LAW = {m: point_law(m) for m in (False, True)}  # by `mixed` (also benchmarks/bench_precision.py)


@wp.func
def point_energy(law: BondLaw, area: wp.float64, inv_lc: wp.float64, sigma: wp.float64,
                 tau: wp.vec3d) -> wp.float64:
    """Elastic energy of one bond point [J]: ½ A L_c (σ²/D11 + |τ⃗|²/D22)."""
    return HALF * area / inv_lc * (sigma * sigma / law.d11 + wp.dot(tau, tau) / law.d22)


def bond_force_kernel(extrapolate: bool, diagnostics: bool, mixed: bool):
    """The bond kernel of one placement, output and precision: ``extrapolate`` (the ``moment``
    placement's corner check, module docstring) and ``diagnostics`` (per-point output into
    BondDiag, for BondPhase.probe) are compiled in or out, so the step's kernel carries neither
    the corner sums of the other placement nor the probe's stores; ``mixed`` does the per-point
    work in float32 after the bond's relative transform was formed in float64 (module
    docstring). `workers` threads each take every workers-th bond: one thread per bond on a GPU,
    one thread on the CPU, where every thread of a launch copies the kernel's struct arguments
    (BondPhase.workers). ptxas sm_90, the step's kernels: moment 216 registers (mixed 127),
    corners 126 (96), no spills."""
    tag = ("moment" if extrapolate else "corners") + ("_mixed" if mixed else "") + ("_probe" if diagnostics else "")
    S = wp.float32 if mixed else wp.float64  # per-point scalar, vector, matrix, quaternion
    V = wp.vec3f if mixed else wp.vec3d
    M = wp.mat33f if mixed else wp.mat33d
    Q = wp.quatf if mixed else wp.quatd
    point_stress_s = POINT_LAW[mixed]

    @wp.func(name=f"bond_step_{tag}")
    def bond_step(bodies: Bodies, B: BondArrays, law: BondLaw, log: BreakLog, step: wp.array(dtype=wp.int32),
                  diag: BondDiag, handover: ContactHandover, b: int):
        mask = B.mask[b]
        if mask == 0:
            return
        ij = B.body[b]
        i = ij[0]
        j = ij[1]
        xi = bodies.x[i]
        qi = bodies.q[i]
        xj = bodies.x[j]
        qj = bodies.q[j]
        q_ij = wp.quat_inverse(qi) * qj  # R_iᵀ R_j
        q_rel = q_ij * B.q_ji[b]
        delta = V(wp.quat_rotate_inv(qi, xj - xi) + wp.quat_rotate(q_ij, B.t_ji[b]))
        qv = V(S(q_rel[0]), S(q_rel[1]), S(q_rel[2]))
        qw2 = S(2.0) * S(q_rel[3])
        n0 = V(B.normal[b])
        nb = wp.normalize(n0 + wp.quat_rotate(Q(q_rel), n0))
        inv_lc = S(B.inv_lc[b])
        d11 = S(law.d11)
        d22 = S(law.d22)
        p0 = B.pstart[b]
        npt = B.pstart[b + 1] - p0

        v0 = V()
        om = V()
        gam = S(0.0)
        if law.damped == 1:
            gam = S(B.damp[b])
            wi = wp.quat_rotate_inv(qi, bodies.w[i])
            wj = wp.quat_rotate_inv(qi, bodies.w[j])
            v0 = V(wp.quat_rotate_inv(qi, bodies.v[j] - bodies.v[i]) + wp.cross(wj, wp.quat_rotate_inv(qi, xi - xj)))
            om = V(wj - wi)
        sqrt_d11 = S(law.sqrt_d11)
        sqrt_d22 = S(law.sqrt_d22)

        f_sum = V()
        t_i = V()
        t_j = V()
        # area-weighted sums for the linear stress field (extrapolate)
        a_sum = S(0.0)
        c_sum = V()
        s0 = S(0.0)
        s1 = V()
        t0 = V()
        t1 = M()
        for k in range(npt):
            if (mask & (1 << k)) != 0:
                p = V(B.point[p0 + k])
                ak = S(B.area[p0 + k])
                d, s, tv = point_stress_s(d11, d22, p, delta, qv, qw2, nb, inv_lc)
                f = ak * (s * nb + tv)
                if law.damped == 1:
                    vr = v0 + wp.cross(om, p)
                    vn = wp.dot(vr, nb)
                    f = f + (ak * gam) * (sqrt_d11 * vn * nb + sqrt_d22 * (vr - vn * nb))
                f_sum = f_sum + f
                t_i = t_i + wp.cross(p, f)
                t_j = t_j + wp.cross(p + d, f)
                if wp.static(extrapolate):
                    a_sum += ak
                    c_sum = c_sum + ak * p
                    s0 += ak * s
                    s1 = s1 + (ak * s) * p
                    t0 = t0 + ak * tv
                    t1 = t1 + ak * wp.outer(tv, p)
                if wp.static(diagnostics):
                    g = p0 + k
                    s64 = wp.float64(s)
                    tv64 = wp.vec3d(tv)
                    diag.sigma[g] = s64
                    diag.tau[g] = wp.quat_rotate(qi, tv64)
                    diag.strain[g] = wp.vec2d(s64 / law.d11, wp.length(tv64) / law.d22)
                    diag.force[g] = wp.quat_rotate(qi, wp.vec3d(f))
                    diag.pos[g] = xi + wp.quat_rotate(qi, wp.vec3d(p))
                    diag.energy[g] = point_energy(law, wp.float64(ak), wp.float64(inv_lc), s64, tv64)
        if wp.static(diagnostics):
            diag.normal[b] = wp.quat_rotate(qi, wp.vec3d(nb))

        fw = wp.quat_rotate(qi, wp.vec3d(f_sum))
        add_wrench(bodies.f, bodies.t, i, fw, wp.quat_rotate(qi, wp.vec3d(t_i)))
        add_wrench(bodies.f, bodies.t, j, -fw, -(wp.quat_rotate(qi, wp.vec3d(t_j)) + wp.cross(xi - xj, fw)))

        full = (1 << npt) - 1
        use_field = wp.static(extrapolate) and mask == full
        cen = V()
        s_bar = S(0.0)
        m_s = V()
        t_bar = V()
        m_t = M()
        if use_field:
            cen = c_sum / a_sum
            s_bar = s0 / a_sum
            m_s = s1 - s0 * cen
            t_bar = t0 / a_sum
            m_t = t1 - wp.outer(t0, cen)
        new_mask = mask
        lost = int(0)
        # second pass: the stresses checked, from the linear field or, without it, the point's own
        # (recomputed: cheaper on a GPU than keeping them in a dynamically indexed local array,
        # which lives in local memory)
        for k in range(npt):
            bit = 1 << k
            if (mask & bit) != 0:
                sf = S(0.0)
                tf = S(0.0)
                if use_field:
                    e = V(B.extrap[p0 + k])
                    sf = s_bar + wp.dot(e, m_s)
                    tf = wp.length(t_bar + m_t * e)
                else:
                    d_own, s_own, t_own = point_stress_s(d11, d22, V(B.point[p0 + k]), delta, qv, qw2, nb, inv_lc)
                    sf = s_own
                    tf = wp.length(t_own)
                if wp.static(diagnostics):
                    diag.sigma_f[p0 + k] = wp.float64(sf)
                    diag.tau_f[p0 + k] = wp.float64(tf)
                mode = int(0)
                if wp.float64(sf) > law.sigma_t:
                    mode = MODE_TENSION
                elif wp.float64(tf) > law.cohesion + wp.max(-wp.float64(sf), F0) * law.tan_phi:
                    mode = MODE_SHEAR
                if mode != 0:
                    new_mask = new_mask & (~bit)
                    lost += 1
                    B.point_state[p0 + k] = mode
                    slot = wp.atomic_add(log.count, 0, 1)
                    if slot < log.capacity:
                        p = V(B.point[p0 + k])
                        d_f, s_f, t_f = point_stress_s(d11, d22, p, delta, qv, qw2, nb, inv_lc)
                        log.step[slot] = step[0]
                        log.bond[slot] = b
                        log.point[slot] = k
                        log.mode[slot] = mode
                        log.pos[slot] = xi + wp.quat_rotate(qi, wp.vec3d(p))
                        log.sigma[slot] = wp.float64(sf)
                        log.tau[slot] = wp.float64(tf)
                        log.energy[slot] = point_energy(law, wp.float64(B.area[p0 + k]), wp.float64(inv_lc),
                                                        wp.float64(s_f), wp.vec3d(t_f))
        if lost > 0:
            B.mask[b] = new_mask
            left = B.intact[b] - lost
            B.intact[b] = left
            wp.atomic_add(log.totals, TOT_POINTS, lost)
            if left == 0:
                wp.atomic_add(log.totals, TOT_BONDS, 1)
                pair_slot = handover.bond_slot[b]  # contact takes the pair over from the next step on
                if pair_slot >= 0:
                    handover.listed.slot[wp.atomic_add(handover.listed.n, 0, 1)] = pair_slot
                    handover.list_due[0] = 1

    @wp.kernel(name=f"bond_forces_{tag}")
    def bond_forces(bodies: Bodies, B: BondArrays, law: BondLaw, log: BreakLog, step: wp.array(dtype=wp.int32),
                    diag: BondDiag, handover: ContactHandover, workers: int):
        b = wp.tid()
        while b < B.mask.shape[0]:
            bond_step(bodies, B, law, log, step, diag, handover, b)
            b += workers

    return bond_forces


BOND_KERNELS = {(e, g, m): bond_force_kernel(e, g, m) for e in (False, True) for g in (False, True)
                for m in (False, True)}


# ----------------------------------------------------------------------------- virtual-test helpers


@wp.struct
class Anchors:
    """Springs from body points to moving world targets plus prescribed forces (virtual tests).

    Force on the body at its point p (world): force0 + force_rate t + k∘(target + velocity t − p)
    + c∘(velocity − v_p), per world axis; t = step × dt."""

    body: wp.array(dtype=wp.int32)
    point: wp.array(dtype=wp.vec3d)  # body frame [m]
    target: wp.array(dtype=wp.vec3d)  # world, at t = 0 [m]
    velocity: wp.array(dtype=wp.vec3d)  # of the target [m/s]
    stiffness: wp.array(dtype=wp.vec3d)  # [N/m] per world axis
    damping: wp.array(dtype=wp.vec3d)  # [N s/m] per world axis
    force0: wp.array(dtype=wp.vec3d)  # [N]
    force_rate: wp.array(dtype=wp.vec3d)  # [N/s]
    out: wp.array(dtype=wp.vec3d)  # force applied in the last step [N]


@wp.kernel
def anchor_forces(bodies: Bodies, a: Anchors, step: wp.array(dtype=wp.int32), dt: wp.float64,
                  ramp_time: wp.float64):
    """Targets start at rest and reach their velocity over ramp_time (constant acceleration), so a
    displacement-controlled test starts without a velocity jump: s(t) = t²/(2T) then t − T/2."""
    k = wp.tid()
    i = a.body[k]
    xi = bodies.x[i]
    qi = bodies.q[i]
    r = wp.quat_rotate(qi, a.point[k])
    p = xi + r
    vp = bodies.v[i] + wp.cross(bodies.w[i], r)
    t = wp.float64(step[0]) * dt
    s = t
    sdot = F1
    if t < ramp_time:
        s = HALF * t * t / ramp_time
        sdot = t / ramp_time
    else:
        s = t - HALF * ramp_time
    vel = a.velocity[k]
    f = a.force0[k] + t * a.force_rate[k] + wp.cw_mul(a.stiffness[k], a.target[k] + s * vel - p)
    f = f + wp.cw_mul(a.damping[k], sdot * vel - vp)
    wp.atomic_add(bodies.f, i, f)
    wp.atomic_add(bodies.t, i, wp.cross(r, f))
    a.out[k] = f


@wp.kernel
def body_drag(bodies: Bodies, inertia: wp.array(dtype=wp.vec3d), alpha_arr: wp.array(dtype=wp.float64)):
    """Mass-proportional drag −α m v, −α I ω on dynamic bodies (dynamic relaxation to a static
    state); α [1/s] lives in a device array so that it can change between captured blocks."""
    i = wp.tid()
    if bodies.flags[i] != FLAG_DYNAMIC:
        return
    alpha = alpha_arr[0]
    q = bodies.q[i]
    m = F1 / bodies.inv_mass[i]
    wb = wp.quat_rotate_inv(q, bodies.w[i])
    wp.atomic_add(bodies.f, i, -(alpha * m) * bodies.v[i])
    wp.atomic_add(bodies.t, i, -alpha * wp.quat_rotate(q, wp.cw_mul(inertia[i], wb)))

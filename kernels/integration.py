"""Explicit time integration of rigid bodies (SPEC §5).

Translation: symplectic Euler. Rotation: torque kick of the body-frame angular momentum, then the
torque-free motion by the symmetric splitting of Dullweber, Leimkuhler & McLachlan (1997):
exact rotations about the body axes x(h/2) y(h/2) z(h) y(h/2) x(h/2). The splitting is explicit,
keeps |L| to rounding and the energy error bounded (no drift), gyroscopic term included.
"""
from typing import Any

import warp as wp

from .broad_phase import Motion, check_motion, count_step
from .contact import ERR_NAN_BODY, ERR_NAN_STEP, FLAG_FIXED, FLAG_KINEMATIC, Bodies
from .geometry import F0, F1

wp.set_module_options({"enable_backward": False})


# Taylor coefficients of sin and cos, as float64 constants: a literal quotient in a kernel
# (1.0 / 6.0) is formed in float32, 3e-8 off
SIN_3 = wp.constant(wp.float64(-1.0 / 6.0))
SIN_5 = wp.constant(wp.float64(1.0 / 120.0))
SIN_7 = wp.constant(wp.float64(-1.0 / 5040.0))
COS_2 = wp.constant(wp.float64(-0.5))
COS_4 = wp.constant(wp.float64(1.0 / 24.0))
COS_6 = wp.constant(wp.float64(-1.0 / 720.0))
COS_8 = wp.constant(wp.float64(1.0 / 40320.0))
SMALL_HALF_ANGLE = wp.constant(wp.float64(0.03125))  # [rad]: 1/32, where the polynomials hold


@wp.func
def sin_cos(x: Any):
    """sin x, cos x [x in rad]. For |x| <= 1/32 (the half-angles of a step's sub-rotations are far
    smaller) by their Taylor polynomials to x⁷ and x⁸, whose truncation (x⁹/9!, x¹⁰/10!) is below
    1e-19 of float64's half ulp there: no argument reduction on the integration's dependent path.
    Generic over the precision (the coefficients rounded to it)."""
    if wp.abs(x) > type(x)(SMALL_HALF_ANGLE):
        return wp.sin(x), wp.cos(x)
    x2 = x * x
    s = x + x * x2 * (type(x)(SIN_3) + x2 * (type(x)(SIN_5) + x2 * type(x)(SIN_7)))
    c = type(x)(1.0) + x2 * (type(x)(COS_2) + x2 * (type(x)(COS_4) + x2 * (type(x)(COS_6) + x2 * type(x)(COS_8))))
    return s, c


@wp.func
def rotate_about_body_axis(q: Any, L: Any, inv_inertia: Any, axis: int, h: Any):
    """Exact flow of H_axis = L_axis² / (2 I_axis) over h: returns (q, L_body); inv_inertia: the
    principal moments' reciprocals. Generic over the precision (quatd/vec3d/float64 in the
    engine; float32 in the precision test)."""
    s, c = sin_cos(type(h)(0.5) * h * L[axis] * inv_inertia[axis])
    e = type(L)()
    e[axis] = s
    dq = type(q)(e[0], e[1], e[2], c)  # the rotation by h L_axis / I_axis about the body axis
    return q * dq, wp.quat_rotate_inv(dq, L)


@wp.func
def free_rotation(q: Any, L: Any, inv_inertia: Any, dt: Any):
    """Torque-free motion over dt by the symmetric splitting x(h/2) y(h/2) z(h) y(h/2) x(h/2):
    (orientation body -> world, body-frame angular momentum) -> the same after dt; inv_inertia:
    the principal moments' reciprocals."""
    h = type(dt)(0.5) * dt
    q, L = rotate_about_body_axis(q, L, inv_inertia, 0, h)
    q, L = rotate_about_body_axis(q, L, inv_inertia, 1, h)
    q, L = rotate_about_body_axis(q, L, inv_inertia, 2, dt)
    q, L = rotate_about_body_axis(q, L, inv_inertia, 1, h)
    q, L = rotate_about_body_axis(q, L, inv_inertia, 0, h)
    return wp.normalize(q), L


@wp.func
def integrate_body(bodies: Bodies, inertia: wp.array(dtype=wp.vec3d), gravity: wp.vec3d, dt: wp.float64,
                   step: wp.array(dtype=wp.int32), errors: wp.array(dtype=wp.int32), motion: Motion, i: int):
    """Advance body i one step; its force/torque must hold this step's totals (world frame). The
    pose it reaches goes through the lists' motion check (broad_phase.check_motion); a fixed
    body's never moves."""
    flag = bodies.flags[i]
    if flag == FLAG_FIXED:
        return
    x = bodies.x[i]
    q = bodies.q[i]
    v = bodies.v[i]
    w = bodies.w[i]
    if flag == FLAG_KINEMATIC:
        x = x + v * dt
        wl = wp.length(w)
        if wl > F0:
            q = wp.normalize(wp.quat_from_axis_angle(w / wl, wl * dt) * q)
    else:
        v = v + (bodies.f[i] * bodies.inv_mass[i] + gravity) * dt
        x = x + v * dt
        I = inertia[i]
        inv_I = wp.vec3d(F1 / I[0], F1 / I[1], F1 / I[2])  # three divisions side by side, then products
        wb = wp.quat_rotate_inv(q, w)
        L = wp.cw_mul(I, wb) + wp.quat_rotate_inv(q, bodies.t[i]) * dt
        q, L = free_rotation(q, L, inv_I, dt)
        w = wp.quat_rotate(q, wp.cw_mul(L, inv_I))
    s = x[0] + x[1] + x[2] + v[0] + v[1] + v[2] + w[0] + w[1] + w[2]
    if not wp.isfinite(s):
        if errors[ERR_NAN_BODY] == 0:  # keep the first step (and a body of it) that went bad
            errors[ERR_NAN_BODY] = i + 1
            errors[ERR_NAN_STEP] = step[0]
    check_motion(motion, i, x, q)  # before the stores, so that its loads need not wait for them (aliasing)
    bodies.x[i] = x
    bodies.q[i] = q
    bodies.v[i] = v
    bodies.w[i] = w


@wp.kernel
def integrate_bodies(
    bodies: Bodies,
    inertia: wp.array(dtype=wp.vec3d),
    gravity: wp.vec3d,
    dt: wp.float64,
    step: wp.array(dtype=wp.int32),
    errors: wp.array(dtype=wp.int32),
    motion: Motion,
    halt: wp.array(dtype=wp.int32),
    workers: int,
):
    """Last in a step: advance every body one step (integrate_body) and check the poses it
    reaches against the lists' references, `workers` threads each taking every workers-th body
    (launching.launch_loop); thread 0 also counts the step toward the rebuild interval
    (broad_phase.count_step). step[0]: the index of this step (contact_candidates.begin_step),
    for error reports. Nothing while halt[0] != 0 (a captured block's step after the skin
    trigger, dpdem_warp.simulator)."""
    if halt[0] != 0:
        return
    i = wp.tid()
    if i == 0:
        count_step(motion)
    while i < bodies.x.shape[0]:
        integrate_body(bodies, inertia, gravity, dt, step, errors, motion, i)
        i += workers

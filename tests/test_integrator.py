"""Torque-free rigid-body rotation (SPEC §5): a lone box, no gravity, no contacts, explicit dt.

The integrator (kernels/integration.py) kicks the body-frame angular momentum with the torque,
then applies the symmetric Dullweber-Leimkuhler-McLachlan splitting x(h/2) y(h/2) z(h) y(h/2)
x(h/2) of exact rotations about the body axes. Each sub-step is a rotation of L, so |L| and the
world-frame L are kept to rounding; the energy error is O((|ω| dt)²) and bounded (no drift).
All runs cover ten periods of the body-frame motion with |ω| dt ≈ 0.005.
"""
import math
import os
import sys

import numpy as np
import pytest
import warp as wp
from scipy.integrate import solve_ivp

from dpdem_warp.kernels.integration import free_rotation, sin_cos

sys.path.insert(0, os.path.dirname(__file__))
from dem_scenes import free_body, spin  # noqa: E402

DT = 0.0025  # [s]; |ω| ≈ 2.1 rad/s below, so |ω| dt ≈ 0.005
N_PERIODS = 10
# 1e-6 relative over ten periods (the spec's figure). Measured: energy ≤ 1.1e-7 (the bounded
# O((|ω| dt)²) splitting error), |L| and world L ≤ 1e-11 (rounding). A first-order scheme (e.g.
# explicit Euler on Euler's equations) drifts by ~|ω| dt per radian, 1e-2 here; a quaternion
# update composed on the wrong side keeps E and |L| but not the world-frame L vector.
CONSERVATION_TOL = 1e-6


def euler_equations(inertia):
    I1, I2, I3 = inertia

    def rhs(_t, w):
        return [(I2 - I3) / I1 * w[1] * w[2], (I3 - I1) / I2 * w[2] * w[0], (I1 - I2) / I3 * w[0] * w[1]]

    return rhs


def check_conservation(inertia, w_body, L_world):
    energy = 0.5 * np.einsum("ij,ij->i", w_body, w_body * inertia)
    L_norm = np.linalg.norm(L_world, axis=1)
    assert np.abs(energy / energy[0] - 1.0).max() < CONSERVATION_TOL
    assert np.abs(L_norm / L_norm[0] - 1.0).max() < CONSERVATION_TOL
    assert np.abs(L_world - L_world[0]).max() / L_norm[0] < CONSERVATION_TOL


def test_symmetric_top_precession(device):
    """Box lx = ly ≠ lz (a flat plate, I3 > I1 = I2), ω off the symmetry axis: in the body frame
    ω_perp turns about e3 at Ω = (I3 − I1)/I1 ω3 (counter-clockwise for Ω > 0)."""
    w0 = np.array([0.6, 0.3, 2.0])
    model, state, sim = free_body(device, (1.0, 1.0, 0.3), w0, DT)
    inertia = model.inertia_host[0]
    assert inertia[0] == pytest.approx(inertia[1], rel=1e-9) and inertia[2] > 1.5 * inertia[0]
    I1, I3 = 0.5 * (inertia[0] + inertia[1]), inertia[2]
    omega = (I3 - I1) / I1 * w0[2]
    n = int(math.ceil(N_PERIODS * 2.0 * math.pi / abs(omega) / DT))
    w_body, L_world = spin(model, state, sim, n)
    t = np.arange(n + 1) * DT
    angle = np.unwrap(np.arctan2(w_body[:, 1], w_body[:, 0]))
    rate = np.polyfit(t, angle, 1)[0]
    # 0.1 % (the spec's figure); measured 7e-6, the O((|ω| dt)²) phase error of the splitting.
    # A missing gyroscopic term gives rate 0, a wrong sign -Ω, swapped principal axes another ratio.
    assert rate == pytest.approx(omega, rel=1e-3)
    # the cone angle is constant: |ω_perp| and ω3 keep their initial values (measured 1.6e-6 and
    # 5e-8: the x/y sub-rotations exchange L2, L3 at O(dt²)); 1e-5 and 1e-6 leave a 6-20× margin
    np.testing.assert_allclose(np.linalg.norm(w_body[:, :2], axis=1), np.linalg.norm(w0[:2]), rtol=1e-5)
    np.testing.assert_allclose(w_body[:, 2], w0[2], rtol=1e-6)
    check_conservation(inertia, w_body, L_world)


def test_asymmetric_body_conserves_energy_and_momentum(device):
    """Box with three distinct moments, ω near the axis of largest moment (stable)."""
    w0 = np.array([0.2, 0.3, 1.5])
    model, state, sim = free_body(device, (1.0, 1.4, 0.35), w0, DT)
    inertia = model.inertia_host[0]
    assert len({round(float(i) / inertia.max(), 3) for i in inertia}) == 3  # truly asymmetric
    # period of the body-frame motion from an accurate solution of Euler's equations
    rhs = euler_equations(inertia)
    probe = solve_ivp(rhs, (0.0, 40.0), w0, method="DOP853", rtol=1e-12, atol=1e-14, dense_output=True)
    tp = np.linspace(0.0, 40.0, 40001)
    w1 = probe.sol(tp)[0]
    up = tp[1:][(w1[:-1] < 0.0) & (w1[1:] >= 0.0)]
    assert up.size >= 3
    period = float(np.diff(up).mean())
    n = int(math.ceil(N_PERIODS * period / DT))
    w_body, L_world = spin(model, state, sim, n)
    check_conservation(inertia, w_body, L_world)
    # the body-frame trajectory itself follows Euler's equations: 1e-3 of |ω| after ten periods
    # (measured 1.7e-4, the accumulated O(dt²) phase error); an inertia or sign error, or a
    # gyroscopic term of the wrong size, puts the solution out of phase within one period.
    t = np.arange(n + 1) * DT
    ref = solve_ivp(rhs, (0.0, t[-1]), w0, t_eval=t, method="DOP853", rtol=1e-12, atol=1e-14).y.T
    assert np.abs(w_body - ref).max() / np.linalg.norm(w0) < 1e-3


def free_rotation_kernel(quat, vec, scalar):
    """One thread: n steps of the engine's torque-free splitting (kernels/integration.free_rotation)
    in the given precision, recording body-frame ω and world-frame L before each step."""

    @wp.kernel(module="unique")
    def run(q0: quat, L0: vec, inertia: vec, dt: scalar, w_body: wp.array(dtype=vec), L_world: wp.array(dtype=vec)):
        q = q0
        L = L0
        one = scalar(1.0)
        for i in range(w_body.shape[0]):
            w_body[i] = wp.cw_div(L, inertia)
            L_world[i] = wp.quat_rotate(q, L)
            q, L = free_rotation(q, L, wp.cw_div(vec(one, one, one), inertia), dt)

    return run


def test_torque_free_precision_float32_figure():
    """The float32 figure of the torque-free test (issue: 'state the float32 figure'): the same
    splitting, run in float32 and float64 on the symmetric top of test_symmetric_top_precession
    (plate 1 × 1 × 0.3, unit mass, ten precession periods = 15,053 steps, |ω| dt ≈ 0.005).
    float64 stays within the 1e-6 of CONSERVATION_TOL (measured: energy 8.5e-8, |L| 6.5e-13).
    float32 drifts: measured energy 1.5e-3, |L| 7.3e-4, world L 7.4e-4, growing linearly: each
    float32 sub-rotation scales L by |dq|² = 1 ± O(ε32) with a bias, 5 per step, 15,053 × 5 × 6e-8
    = 4.5e-3 at most. So float32 orientations need float64 angular momentum (or a renormalised
    |L|) for runs of 1e4 steps and more; the engine stays float64 (SPEC §7)."""
    w0 = np.array([0.6, 0.3, 2.0])
    inertia = np.array([1.0 + 0.09, 1.0 + 0.09, 2.0]) / 12.0
    omega = (inertia[2] - inertia[0]) / inertia[0] * w0[2]
    n = int(math.ceil(N_PERIODS * 2.0 * math.pi / abs(omega) / DT))
    drift = {}
    for name, quat, vec, scalar in (("float32", wp.quatf, wp.vec3f, wp.float32),
                                    ("float64", wp.quatd, wp.vec3d, wp.float64)):
        w_body = wp.zeros(n, dtype=vec, device="cpu")
        L_world = wp.zeros(n, dtype=vec, device="cpu")
        wp.launch(free_rotation_kernel(quat, vec, scalar), 1,
                  [quat(0.0, 0.0, 0.0, 1.0), vec(*(inertia * w0)), vec(*inertia), scalar(DT), w_body, L_world],
                  device="cpu")
        w, Lw = w_body.numpy().astype(np.float64), L_world.numpy().astype(np.float64)
        energy = 0.5 * np.einsum("ij,ij->i", w, w * inertia)
        L_norm = np.linalg.norm(Lw, axis=1)
        drift[name] = (np.abs(energy / energy[0] - 1.0).max(), np.abs(L_norm / L_norm[0] - 1.0).max(),
                       np.abs(Lw - Lw[0]).max() / L_norm[0])
        print(f"{name}: {n} steps, max relative drift: energy {drift[name][0]:.2e}, |L| {drift[name][1]:.2e}, "
              f"world L {drift[name][2]:.2e}")
    assert max(drift["float64"]) < CONSERVATION_TOL
    # the rounding bound above; a splitting error would show in float64 first
    assert max(drift["float32"]) < n * 5 * np.finfo(np.float32).eps / 2


def sin_cos_kernel(scalar):
    """Thread per argument: integration.sin_cos in the given precision."""

    @wp.kernel(module="unique")
    def run(x: wp.array(dtype=scalar), s: wp.array(dtype=scalar), c: wp.array(dtype=scalar)):
        i = wp.tid()
        si, ci = sin_cos(x[i])
        s[i] = si
        c[i] = ci

    return run


@pytest.mark.parametrize("scalar, dtype, ulps", [(wp.float64, np.float64, 2.0), (wp.float32, np.float32, 2.0)])
def test_sin_cos_matches_the_library(scalar, dtype, ulps):
    """The sub-rotations' sine and cosine (Taylor polynomials to x⁷ and x⁸ for |x| <= 1/32, the
    library beyond) against numpy's, to 2 ulps of the result (measured: 1.0 in float64, 0.5 in
    float32; the polynomials' truncation is below 1e-19 ulp there, the rest is rounding): over |x|
    up to 1/32 (a step's half-angles are 1e-5 to 1e-3), across the switch, and beyond it. A wrong
    coefficient is off by far more: a dropped x⁷ term by 2,000 ulps at x = 1/32, coefficients
    formed in float32 (a literal 1.0 / 6.0 in a kernel) by 44,000."""
    x = np.concatenate([np.linspace(-1.0 / 32.0, 1.0 / 32.0, 4001), [1e-12, -3e-7, 0.0],
                        np.nextafter(np.array([1.0 / 32.0, -1.0 / 32.0]), 0.0), [0.04, -0.5, 2.0, 10.0]])
    x = x.astype(dtype)
    xs = wp.array(x, dtype=scalar, device="cpu")
    s = wp.zeros(len(x), dtype=scalar, device="cpu")
    c = wp.zeros(len(x), dtype=scalar, device="cpu")
    wp.launch(sin_cos_kernel(scalar), len(x), [xs, s, c], device="cpu")
    x64 = x.astype(np.float64)
    for got, ref in ((s.numpy(), np.sin(x64)), (c.numpy(), np.cos(x64))):
        ulp = np.spacing(np.abs(ref).astype(dtype)).astype(np.float64)
        err = np.abs(got.astype(np.float64) - ref) / np.maximum(ulp, np.finfo(dtype).tiny)
        assert err.max() <= ulps, f"{err.max():.2f} ulps at x = {x[int(np.argmax(err))]}"

"""Stable time step (SPEC §5): dt_stable = min over bodies of sqrt(m_eff / k_eff).

Contacts: the Hertz tangent stiffness at the overlap reached by an impact at the reference speed,
``k_eff = n_sub · 1.5 k_n sqrt(δ_max)``, ``k_n = 4/3 E* sqrt(r)`` (vertex on face, the stiffest
pattern), ``δ_max = (15 m v² / (16 E* sqrt(r)))^(2/5)``, with n_sub parallel sub-contacts (a face
on a face). ``m_eff = min(m, I_min / R²)`` covers rotation about the contact lever arm R.
dt_stable is about 1/ω_max, half the linear stability limit 2/ω of symplectic Euler; user steps
above it are refused. Other phases (bonds) add their own limits through ``extra_limits``.
"""
from __future__ import annotations

import numpy as np


class TimeStepError(ValueError):
    """A user time step above the stable limit."""


def contact_time_step(model, reference_speed: float, n_sub: int = 4) -> float:
    """dt_stable [s] of the contact law for a scene whose impacts stay below reference_speed [m/s]."""
    tables = model.materials.contact_tables(1.0)
    n_mat = len(model.materials.materials)
    estar = tables["estar"].reshape(n_mat, n_mat).max(axis=1)
    mats = model.body_material.numpy()
    dyn = model.body_kind == 0
    if not dyn.any():
        return np.inf
    r = np.array([model.shapes[s].radius for s in model.body_shape_host])[dyn]
    m = model.mass[dyn]
    i_min = model.inertia_host[dyn].min(axis=1)
    es = estar[mats[dyn]]
    r = np.maximum(r, 1e-12)
    delta = (15.0 * m * reference_speed**2 / (16.0 * es * np.sqrt(r))) ** 0.4
    k_eff = n_sub * 1.5 * (4.0 / 3.0) * es * np.sqrt(r) * np.sqrt(delta)
    m_eff = np.minimum(m, i_min / model.bounds[dyn] ** 2)
    return float(np.min(np.sqrt(m_eff / k_eff)))


def choose_time_step(dt_stable: float, dt: float | None, dt_factor: float) -> float:
    """The user's dt if given and stable, else dt_factor × dt_stable."""
    if not 0 < dt_factor <= 1:
        raise TimeStepError(f"dt_factor={dt_factor} must be in (0, 1]")
    if dt is None:
        if not np.isfinite(dt_stable):
            raise TimeStepError("no stiffness in the scene bounds the time step: give dt explicitly")
        return dt_factor * dt_stable
    if not dt > 0:
        raise TimeStepError(f"dt={dt} s must be > 0")
    if dt > dt_stable:
        raise TimeStepError(f"dt={dt:.4g} s is above the stable limit {dt_stable:.4g} s "
                            f"(allowed: 0 < dt <= {dt_stable:.4g} s; default {dt_factor} × limit)")
    return float(dt)

"""Materials, material-pair contact tables and the restitution → damping mapping (SPEC §3).

Damping mapping. With ``F_n = k δ^1.5 + C δ^0.5 δ̇`` and impact speed v, the scalings
``δ = D x``, ``t = (D/v) τ`` with ``D = (m* v² / k)^(2/5)`` turn the impact into
``x'' = -max(x^1.5 + β x^0.5 x', 0)``, ``x(0) = 0``, ``x'(0) = 1``, with ``β = C v / (k D)``.
The restitution e = -x'(end) depends on β alone; it is solved once on the host (ODE + bisection)
and ``C = β k^(3/5) m*^(2/5) v^(-1/5)``: the kernel gets ``damp = β v_cal^(-1/5)``. Because this
damping law makes e depend on the impact speed, e is exact at the calibration speed v_cal only.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy.integrate import solve_ivp


class MaterialError(ValueError):
    """Invalid material or material-pair parameter."""


@dataclass(frozen=True)
class Material:
    """Bulk material of bodies. SI units."""

    name: str
    density: float  # [kg/m^3]
    young: float  # Young's modulus E [Pa]
    poisson: float  # Poisson's ratio ν
    friction: float = 0.3  # Coulomb μ against the same material
    restitution: float = 0.5  # normal restitution e at the calibration speed

    def validate(self) -> None:
        checks = [
            ("density", self.density, self.density > 0, "> 0 kg/m^3"),
            ("young", self.young, self.young > 0, "> 0 Pa"),
            ("poisson", self.poisson, -1.0 < self.poisson < 0.5, "in (-1, 0.5)"),
            ("friction", self.friction, self.friction >= 0, ">= 0"),
            ("restitution", self.restitution, 0 < self.restitution <= 1, "in (0, 1]"),
        ]
        for field, value, ok, allowed in checks:
            if not (ok and math.isfinite(value)):
                raise MaterialError(f"material '{self.name}': {field}={value} must be {allowed}")


def _impact_restitution(beta: float) -> float:
    """Restitution of the dimensionless impact x'' = -max(x^1.5 + β x^0.5 x', 0)."""

    def rhs(_t, y):
        x, u = y
        xp = max(x, 0.0)
        return [u, -max(xp * math.sqrt(xp) + beta * math.sqrt(xp) * u, 0.0)]

    def leave(_t, y):
        return y[0]

    leave.terminal = True
    leave.direction = -1
    sol = solve_ivp(rhs, (0.0, 50.0), [1e-12, 1.0], events=leave, rtol=1e-11, atol=1e-13, max_step=0.01)
    if sol.t_events[0].size == 0:
        return 0.0  # the body came to rest inside the contact
    return float(-sol.y_events[0][0][1])


@lru_cache(maxsize=256)
def damping_beta(restitution: float) -> float:
    """Dimensionless damping β giving restitution e (bisection on the impact ODE)."""
    if not 0 < restitution <= 1:
        raise MaterialError(f"restitution={restitution} must be in (0, 1]")
    if restitution >= 1.0:
        return 0.0
    lo, hi = 0.0, 1.0
    while _impact_restitution(hi) > restitution:
        hi *= 2.0
        if hi > 1e6:
            raise MaterialError(f"restitution={restitution} is too small to reach with this damping law")
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if _impact_restitution(mid) > restitution:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-10 * hi:
            break
    return 0.5 * (lo + hi)


@dataclass(frozen=True)
class PairProperties:
    """Contact parameters of one material pair."""

    friction: float
    restitution: float


class MaterialTable:
    """Materials and their pair tables. Pair defaults: the smaller friction and restitution of the
    two materials; override per pair with ``set_pair``."""

    def __init__(self) -> None:
        self.materials: list[Material] = []
        self._pairs: dict[tuple[int, int], PairProperties] = {}

    def add(self, material: Material) -> int:
        material.validate()
        self.materials.append(material)
        return len(self.materials) - 1

    def index(self, name: str) -> int:
        for k, m in enumerate(self.materials):
            if m.name == name:
                return k
        raise MaterialError(f"unknown material '{name}' (known: {[m.name for m in self.materials]})")

    def set_pair(self, a: int, b: int, friction: float | None = None, restitution: float | None = None) -> None:
        cur = self.pair(a, b)
        new = PairProperties(cur.friction if friction is None else friction,
                             cur.restitution if restitution is None else restitution)
        if new.friction < 0:
            raise MaterialError(f"pair ({a},{b}): friction={new.friction} must be >= 0")
        if not 0 < new.restitution <= 1:
            raise MaterialError(f"pair ({a},{b}): restitution={new.restitution} must be in (0, 1]")
        self._pairs[(a, b)] = self._pairs[(b, a)] = new

    def pair(self, a: int, b: int) -> PairProperties:
        if (a, b) in self._pairs:
            return self._pairs[(a, b)]
        ma, mb = self.materials[a], self.materials[b]
        return PairProperties(min(ma.friction, mb.friction), min(ma.restitution, mb.restitution))

    def contact_tables(self, calibration_speed: float) -> dict[str, np.ndarray]:
        """Row-major n×n tables for the contact kernel: estar [Pa], rsn, mu, damp."""
        n = len(self.materials)
        out = {k: np.zeros(n * n) for k in ("estar", "rsn", "mu", "damp")}
        for a, ma in enumerate(self.materials):
            for b, mb in enumerate(self.materials):
                k = a * n + b
                out["estar"][k] = 1.0 / ((1 - ma.poisson**2) / ma.young + (1 - mb.poisson**2) / mb.young)
                out["rsn"][k] = 1.0 / (2.0 * (1.0 + 0.5 * (ma.poisson + mb.poisson)))
                p = self.pair(a, b)
                out["mu"][k] = p.friction
                out["damp"][k] = damping_beta(p.restitution) * calibration_speed ** (-0.2)
        return out

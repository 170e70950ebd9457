"""Python API: build a scene in code, run it with outputs and callbacks, pull arrays back.

    from dpdem_warp.api import Scene, PowerLaw, run

    scene = Scene("ship_in_ice", gravity=(0, 0, 0))
    ice = scene.material("ice", density=917, young=5e8, friction=0.3, restitution=0.3)
    steel = scene.material("steel", density=7850, young=2e9, friction=0.1, restitution=0.3)
    floes = scene.add_floe_field(ice, region=(0, -50, 200, 50), thickness=1.0, n_floes=2000,
                                 sizes=PowerLaw(2.0, 8.0, 2.0))
    ship = scene.add_ship(steel, length=40, beam=10, depth=4, position=(-30, 0, 0), speed=2.0)
    sim = scene.simulator(device="cuda:0")
    runner = run(sim, out="runs/ship", scene=scene, duration=10.0, callback=print_load, every=500)
    x = sim.state.numpy()["x"]                   # (N, 3) positions [m]
    loads = runner.load_history()["ship"]        # t, force (k, 3), moment (k, 3)

Everything is SI; z is up, the water surface is z = 0 (SPEC §1). Bodies are added in call order,
so the ids returned by each ``add_*`` index ``sim.state`` arrays. Force phases that are not built
in (bonds, water) are attached with ``add_phase(factory)``, ``factory(model, state) -> phase``.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from . import shapes as shp
from .builder import ModelBuilder
from .kernels.bond import DEFAULT_PRECISION, PRECISIONS
from .materials import Material


class ApiError(ValueError):
    """Bad input to the scene-building API; names the argument and its allowed range."""


def _check(cond, msg):
    if not cond:
        raise ApiError(msg)


@dataclass(frozen=True)
class PowerLaw:
    """Floe size distribution: number density p(d) ∝ d^(-exponent) on [d_min, d_max] [m], d the
    equivalent diameter sqrt(4 A / π). exponent 0 is uniform."""

    d_min: float
    d_max: float
    exponent: float = 2.0

    def sample(self, n: int, rng) -> np.ndarray:
        _check(0 < self.d_min <= self.d_max, f"PowerLaw: need 0 < d_min <= d_max, got {self.d_min}, {self.d_max}")
        u = rng.random(n)
        a, lo, hi = self.exponent, self.d_min, self.d_max
        if lo == hi:
            return np.full(n, lo)
        if abs(a - 1.0) < 1e-12:
            return lo * (hi / lo) ** u
        e = 1.0 - a
        return (lo**e + u * (hi**e - lo**e)) ** (1.0 / e)

    def mean_area(self, rng, n=20000) -> float:
        return float(np.mean(math.pi / 4 * self.sample(n, rng) ** 2))


def random_convex_polygon(rng, n_min=5, n_max=8, jitter=0.2, max_elongation=1.5) -> np.ndarray:
    """A random convex polygon of unit equivalent diameter, its area centroid at the origin, its
    circumradius at most max_elongation × its equivalent radius (redrawn otherwise)."""
    while True:
        p = _random_polygon(rng, n_min, n_max, jitter)
        if 2 * np.linalg.norm(p, axis=1).max() <= max_elongation:
            return p


def _random_polygon(rng, n_min, n_max, jitter):
    n = int(rng.integers(n_min, n_max + 1))
    ang = np.sort(rng.uniform(0, 2 * np.pi, n) + np.linspace(0, 2 * np.pi, n, endpoint=False)) % (2 * np.pi)
    ang = np.sort(ang)
    rad = 1.0 + jitter * rng.uniform(-1, 1, n)
    p = np.column_stack([rad * np.cos(ang), rad * np.sin(ang)])
    from scipy.spatial import ConvexHull

    p = p[ConvexHull(p).vertices]
    x, y = p[:, 0], p[:, 1]
    x1, y1 = np.roll(x, -1), np.roll(y, -1)
    cross = x * y1 - x1 * y
    area = 0.5 * cross.sum()
    c = np.array([((x + x1) * cross).sum(), ((y + y1) * cross).sum()]) / (6 * area)
    p = p - c
    return p / math.sqrt(4 * abs(area) / math.pi)


class Scene:
    """A scene assembled in code. Every ``add_*`` returns body ids (indices into the state arrays).

    The calls are recorded (``config_text()``) and stored with the results as the scene config.
    """

    def __init__(self, name: str = "scene", gravity=(0.0, 0.0, -9.81), seed: int = 0, description: str = ""):
        self.name, self.description, self.seed = name, description, int(seed)
        self.builder = ModelBuilder(gravity=gravity)
        self.rng = np.random.default_rng(seed)
        self._materials: dict[str, int] = {}
        self._phase_factories = []
        self._log = [{"call": "Scene", "name": name, "gravity": list(map(float, gravity)), "seed": seed,
                      "description": description}]
        self.groups: dict[str, list] = {}  # name -> body ids
        self.sheets = []  # (SheetTessellation, body ids) for bond phases
        self.water = None

    def _record(self, call, **kw):
        def clean(v):
            if isinstance(v, (np.ndarray, tuple, list)):
                return [clean(x) for x in v]
            if isinstance(v, np.generic):
                return v.item()
            if isinstance(v, PowerLaw):
                return {"PowerLaw": [v.d_min, v.d_max, v.exponent]}
            return v if isinstance(v, (int, float, str, bool, type(None), dict)) else repr(v)

        self._log.append({"call": call, **{k: clean(v) for k, v in kw.items()}})

    def config_text(self) -> str:
        """JSON list of the build calls (stored as the run's scene_config)."""
        return json.dumps(self._log, indent=1)

    # ---------------------------------------------------------------- materials, bodies

    def material(self, name: str, density: float, young: float, poisson: float = 0.3, friction: float = 0.3,
                 restitution: float = 0.5) -> int:
        """Add a material (SI units: kg/m^3, Pa); returns its index (pass it to add_*)."""
        _check(name not in self._materials, f"material '{name}' defined twice")
        idx = self.builder.add_material(Material(name, density=density, young=young, poisson=poisson,
                                                 friction=friction, restitution=restitution))
        self._materials[name] = idx
        self._record("material", name=name, density=density, young=young, poisson=poisson, friction=friction,
                     restitution=restitution)
        return idx

    def pair(self, a: int, b: int, friction: float | None = None, restitution: float | None = None) -> None:
        """Friction / restitution of the pair of materials a, b (default: the smaller of the two)."""
        self.builder.materials.set_pair(a, b, friction, restitution)
        self._record("pair", a=a, b=b, friction=friction, restitution=restitution)

    def _mat(self, material):
        if isinstance(material, str):
            _check(material in self._materials, f"unknown material '{material}' (known: {sorted(self._materials)})")
            return self._materials[material]
        _check(isinstance(material, (int, np.integer)) and 0 <= material < len(self._materials),
               f"material={material!r} must be a material index in [0, {len(self._materials) - 1}] or a name")
        return int(material)

    def add_body(self, shape, material, position=(0.0, 0.0, 0.0), orientation=(0.0, 0.0, 0.0, 1.0),
                 velocity=(0.0, 0.0, 0.0), angular_velocity=(0.0, 0.0, 0.0), kind: str = "dynamic",
                 name: str | None = None, group: str | None = None) -> int:
        """One body of a ConvexShape (dpdem_warp.shapes); the shape's input frame is placed at
        ``position`` with ``orientation`` (x, y, z, w). kind: dynamic | fixed | kinematic."""
        i = self.builder.add_body(shape, self._mat(material), position=position, orientation=orientation,
                                  velocity=velocity, angular_velocity=angular_velocity, kind=kind, name=name)
        self.groups.setdefault(group or kind, []).append(i)
        return i

    def add_structure(self, shape, material, position=(0.0, 0.0, 0.0), orientation=(0.0, 0.0, 0.0, 1.0),
                      kind: str = "fixed", velocity=(0.0, 0.0, 0.0), angular_velocity=(0.0, 0.0, 0.0),
                      name: str | None = None) -> int:
        """A structure: a fixed body, or a kinematic one moving with the prescribed (constant)
        velocity and angular velocity. Its load is reported under ``name`` (default the shape's)."""
        name = name or shape.name
        _check(kind in ("fixed", "kinematic"), f"add_structure: kind='{kind}' must be fixed or kinematic")
        self._record("add_structure", shape=shape.name, material=material, position=position,
                     orientation=orientation, kind=kind, velocity=velocity, angular_velocity=angular_velocity,
                     name=name)
        return self.add_body(shape, material, position, orientation, velocity, angular_velocity, kind, name, "structures")

    def add_ship(self, material, length: float, beam: float, depth: float, position=(0.0, 0.0, 0.0),
                 speed: float = 1.0, heading_deg: float = 0.0, bow_fraction: float = 0.3, draft: float | None = None,
                 radius: float | None = None, name: str = "ship") -> int:
        """A ship-like kinematic body: a convex hull with a wedge bow (bow_fraction of the length),
        vertical sides, ``depth`` [m] high with its keel at z = -draft (default 0.6 depth),
        centred at ``position`` (x, y; z ignored), moving at ``speed`` [m/s] along the heading
        (degrees from +x, counter-clockwise)."""
        for k, v in (("length", length), ("beam", beam), ("depth", depth)):
            _check(v > 0, f"add_ship: {k}={v} m must be > 0")
        _check(0 < bow_fraction < 1, f"add_ship: bow_fraction={bow_fraction} must be in (0, 1)")
        draft = 0.6 * depth if draft is None else draft
        r = radius if radius is not None else 0.02 * min(beam, depth)
        L, B = length, beam
        xb = L / 2 - bow_fraction * L
        outline = np.array([[-L / 2, -B / 2], [xb, -B / 2], [L / 2, 0.0], [xb, B / 2], [-L / 2, B / 2]])
        hull = shp.extruded_polygon(outline, -draft, depth - draft, r, name=name)
        h = math.radians(heading_deg)
        q = Rotation.from_euler("z", h).as_quat()
        v = (speed * math.cos(h), speed * math.sin(h), 0.0)
        self._record("add_ship", material=material, length=length, beam=beam, depth=depth, position=position,
                     speed=speed, heading_deg=heading_deg, bow_fraction=bow_fraction, draft=draft, radius=r, name=name)
        return self.add_body(hull, material, (position[0], position[1], 0.0), q, v, (0.0, 0.0, 0.0), "kinematic",
                             name, "structures")

    # ---------------------------------------------------------------- ice

    def add_sheet(self, tessellation, material, radius: float, bonds=None, placement: str = "moment",
                  velocity=(0.0, 0.0, 0.0), kind="dynamic", name: str = "ice",
                  bond_precision: str = DEFAULT_PRECISION) -> list[int]:
        """One body per cell of a SheetTessellation (dpdem_warp.sheet: square_sheet, hex_sheet,
        voronoi_sheet), each the cell extruded over the sheet's thickness and dilated by ``radius``
        [m] (dpdem_warp.ice_sheet.add_sheet: identical cells share a shape, bodies in Morton order).
        ``bonds``: a dpdem_warp.bonds.BondMaterial bonds every shared face (``placement``
        'moment' or 'corners', SPEC §4; ``bond_precision`` 'mixed' (default) or 'float64', see
        BondSet.finalize); the BondPhase is attached at build time (one bonded sheet per scene).
        kind: one kind for all cells or a list per cell. Returns body ids in cell order."""
        from .ice_sheet import add_sheet

        _check(radius >= 0, f"add_sheet: radius={radius} m must be >= 0")
        _check(bond_precision in PRECISIONS,
               f"add_sheet: bond_precision={bond_precision!r} must be one of {PRECISIONS}")
        els = add_sheet(self.builder, tessellation, radius, self._mat(material), kind=kind, name_prefix=name)
        ids = [int(i) for i in els.body_ids]
        if any(v != 0 for v in velocity):
            for i in ids:
                self.builder.bodies[i]["v"] = np.asarray(velocity, float)
        self.groups.setdefault(name, []).extend(ids)
        self.sheets.append((tessellation, ids))
        if bonds is not None:
            from .bonds import BondSet

            _check(not any(isinstance(f, _BondFactory) for f in self._phase_factories),
                   "add_sheet: one bonded sheet per scene (dpdem_warp.bonds holds one BondSet per model)")
            self._phase_factories.append(_BondFactory(BondSet.from_sheet(self.builder, tessellation, els.body_ids,
                                                                          bonds, placement), bond_precision))
        self._record("add_sheet", kind_of_sheet=tessellation.kind, cells=len(tessellation.cells),
                     thickness=tessellation.thickness, z_bottom=tessellation.z_bottom, seed=tessellation.seed,
                     material=material, radius=radius, velocity=velocity, name=name,
                     bonds=None if bonds is None else {k: getattr(bonds, k) for k in
                                                       ("young", "poisson", "sigma_t", "cohesion",
                                                        "friction_angle_deg", "damping_ratio")},
                     placement=placement, bond_precision=bond_precision)
        return ids

    def add_floe_field(self, material, region, thickness: float, sizes: PowerLaw = PowerLaw(2.0, 8.0, 2.0),
                       n_floes: int | None = None, concentration: float | None = None, radius: float | None = None,
                       z_bottom: float | None = None, n_outlines: int = 12, n_size_classes: int = 8,
                       gap: float | None = None, velocity=(0.0, 0.0, 0.0), seed: int | None = None,
                       name: str = "floe") -> list[int]:
        """A broken-ice field: ``n_floes`` floes (or as many as make ``concentration``, the ice
        area fraction) in ``region`` = (x0, y0, x1, y1) [m], thickness [m], floating at the
        equilibrium draft (z_bottom default -0.895 thickness).

        Sizes follow ``sizes`` (equivalent diameter [m]); outlines are random convex 5-8-gons,
        ``n_outlines`` of them, scaled to ``n_size_classes`` geometric size classes, so the scene
        has at most n_outlines × n_size_classes distinct shapes (one USD prototype each) however
        many floes it has. Floes are placed largest first by random sequential addition with
        non-overlapping bounding circles (gap [m] between them, default 1% of d_min), each with a
        random heading. Circle packing caps the concentration at about 0.4-0.5; asking for more
        fails naming what was reached. Keep d_max/d_min <= ~4: the broad phase treats elements
        more than 4× the median bounding radius as 'large' (tested against every element).
        Returns the body ids, in placement order sorted along x then y (memory locality)."""
        x0, y0, x1, y1 = map(float, region)
        _check(x1 > x0 and y1 > y0, f"add_floe_field: region={region} must be (x0, y0, x1, y1) with x1 > x0, y1 > y0")
        _check(thickness > 0, f"add_floe_field: thickness={thickness} m must be > 0")
        _check((n_floes is None) != (concentration is None), "add_floe_field: give one of n_floes, concentration")
        _check(n_floes is None or n_floes >= 1, f"add_floe_field: n_floes={n_floes} must be >= 1")
        _check(concentration is None or 0 < concentration < 1,
               f"add_floe_field: concentration={concentration} must be in (0, 1)")
        _check(n_outlines >= 1 and n_size_classes >= 1, "add_floe_field: n_outlines and n_size_classes must be >= 1")
        rng = np.random.default_rng(self.seed if seed is None else seed)
        area = (x1 - x0) * (y1 - y0)
        if n_floes is None:
            n_floes = max(1, int(round(concentration * area / sizes.mean_area(rng))))
        r = radius if radius is not None else min(0.05 * thickness, 0.02 * sizes.d_min)
        gap = 0.01 * sizes.d_min if gap is None else gap
        zb = -0.895 * thickness if z_bottom is None else z_bottom
        # size classes: geometric bins, each floe snapped to the centre of its bin
        edges = np.geomspace(sizes.d_min, sizes.d_max, n_size_classes + 1) if sizes.d_max > sizes.d_min \
            else np.array([sizes.d_min, sizes.d_min])
        centres = np.sqrt(edges[:-1] * edges[1:]) if sizes.d_max > sizes.d_min else np.array([sizes.d_min])
        d = sizes.sample(n_floes, rng)
        cls = np.clip(np.searchsorted(edges, d, side="right") - 1, 0, len(centres) - 1)
        outlines = [random_convex_polygon(rng) for _ in range(n_outlines)]
        out_r = np.array([np.linalg.norm(p, axis=1).max() for p in outlines])
        which = rng.integers(n_outlines, size=n_floes)
        R = out_r[which] * centres[cls] + r + 0.5 * gap  # bounding circle about the placement point
        pos = _rsa(R, (x0, y0, x1, y1), rng)
        placed = np.flatnonzero(~np.isnan(pos[:, 0]))
        if len(placed) < n_floes:
            got = float(np.sum(math.pi / 4 * centres[cls[placed]] ** 2) / area)
            raise ApiError(f"add_floe_field: placed {len(placed)} of {n_floes} floes (concentration {got:.3f}) in "
                           f"region {region}; ask for fewer floes, a lower concentration or a larger region")
        order = np.lexsort((pos[:, 1], np.floor((pos[:, 0] - x0) / (2 * R.max()))))
        shapes = {}
        yaw = rng.uniform(0, 2 * np.pi, n_floes)
        ids = []
        for k in order:
            key = (int(which[k]), int(cls[k]))
            if key not in shapes:
                shapes[key] = shp.extruded_polygon(outlines[key[0]] * centres[key[1]], zb, zb + thickness, r,
                                                   name=f"{name}_o{key[0]}_c{key[1]}")
            q = Rotation.from_euler("z", yaw[k]).as_quat()
            ids.append(self.add_body(shapes[key], material, position=(pos[k, 0], pos[k, 1], 0.0), orientation=q,
                                     velocity=velocity, name=f"{name}_{len(ids)}", group=name))
        self._record("add_floe_field", material=material, region=region, thickness=thickness, sizes=sizes,
                     n_floes=n_floes, radius=r, z_bottom=zb, n_outlines=n_outlines, n_size_classes=n_size_classes,
                     gap=gap, velocity=velocity, seed=self.seed if seed is None else seed, name=name,
                     concentration=float(np.sum(math.pi / 4 * centres[cls] ** 2) / area))
        return ids

    # ---------------------------------------------------------------- water, phases, build

    def add_water(self, level: float = 0.0) -> None:
        """Mark the scene as floating at the water level z = ``level`` [m]: the USD gets a water
        plane and the results a water_z attribute. Buoyancy and drag (SPEC §6) come from a water
        phase (``add_phase``) when one is available; this call adds no force."""
        self.water = {"z": float(level)}
        self._record("add_water", level=level)

    def add_phase(self, factory) -> None:
        """``factory(model, state) -> phase`` is called at build time; the phase is passed to the
        Simulator (``apply(sim)``, optional output protocol of dpdem_warp.outputs)."""
        self._phase_factories.append(factory)
        self._record("add_phase", factory=getattr(factory, "__name__", repr(factory)))

    @property
    def n_bodies(self) -> int:
        return len(self.builder.bodies)

    def build(self, device: str = "cpu"):
        """(model, state, phases) on ``device``."""
        model, state = self.builder.finalize(device)
        if self.water is not None:
            model.extras["water"] = dict(self.water)
        phases = [f(model, state) for f in self._phase_factories]
        return model, state, phases

    def simulator(self, device: str = "cpu", **kwargs):
        """A Simulator of the scene; kwargs go to Simulator (dt, dt_factor, reference_speed, skin,
        rebuild_interval, max_pairs_per_body, vertex_candidates_per_body, block_steps, ...)."""
        from .simulator import Simulator

        model, state, phases = self.build(device)
        return Simulator(model, state, phases=phases + list(kwargs.pop("phases", [])), **kwargs)


class _BondFactory:
    """Scene phase factory: finalises a BondSet into its BondPhase on the built model."""

    __name__ = "bonds"

    def __init__(self, bondset, precision: str):
        self.bondset, self.precision = bondset, precision

    def __call__(self, model, state):
        return self.bondset.finalize(model, precision=self.precision)


def _rsa(R: np.ndarray, region, rng, batch: int | None = None, tries: int = 400) -> np.ndarray:
    """Centres (n, 2) of non-overlapping discs of radii R inside region (NaN where none was
    found): largest first, in batches of similar size; each batch draws candidates for its
    unplaced discs up to ``tries`` times, tested against the placed discs with a k-d tree and
    greedily among themselves (the larger wins)."""
    from scipy.spatial import cKDTree

    x0, y0, x1, y1 = region
    n = len(R)
    batch = batch or int(np.clip(n // 40, 32, 4096))
    pos = np.full((n, 2), np.nan)
    order = np.argsort(-R, kind="stable")
    placed_xy, placed_r = np.zeros((0, 2)), np.zeros(0)
    tree, rmax = None, 0.0
    for b0 in range(0, n, batch):
        pending = order[b0:b0 + batch]
        for _ in range(tries):
            if not len(pending):
                break
            r = R[pending]
            ok = (x1 - x0 > 2 * r) & (y1 - y0 > 2 * r)
            cand = np.column_stack([rng.uniform(x0 + r, np.maximum(x0 + r, x1 - r)),
                                    rng.uniform(y0 + r, np.maximum(y0 + r, y1 - r))])
            if tree is not None:
                for k, js in enumerate(tree.query_ball_point(cand, r + rmax)):
                    if ok[k] and js:
                        if np.any(np.linalg.norm(placed_xy[js] - cand[k], axis=1) < r[k] + placed_r[js]):
                            ok[k] = False
            good = np.flatnonzero(ok)
            if len(good) > 1:
                alive = np.ones(len(good), bool)
                for a, c in sorted(cKDTree(cand[good]).query_pairs(2 * r[good].max())):
                    if alive[a] and alive[c] and \
                            np.linalg.norm(cand[good[a]] - cand[good[c]]) < r[good[a]] + r[good[c]]:
                        alive[c] = False
                good = good[alive]
            if len(good):
                pos[pending[good]] = cand[good]
                placed_xy = np.vstack([placed_xy, cand[good]])
                placed_r = np.concatenate([placed_r, r[good]])
                tree, rmax = cKDTree(placed_xy), float(placed_r.max())
            keep = np.ones(len(pending), bool)
            keep[good] = False
            pending = pending[keep]
    return pos


def run(sim, out=None, scene: Scene | None = None, duration: float | None = None, steps: int | None = None,
        callback=None, every: int | None = None, progress: bool | None = None, close: bool = True,
        overwrite: bool = False, resume: bool = False, **options):
    """Run ``sim`` for ``duration`` [s] or ``steps``, writing into ``out`` (None: no files; loads
    kept in memory), calling ``callback(sim)`` every ``every`` steps. ``options`` are
    OutputOptions fields (usd, usd_interval, snapshot_interval, series_interval, load_every,
    checkpoint_interval, flush_interval, xdmf, output_interval). Returns the Runner (closed unless
    close=False; its ``summary`` holds the RunSummary; ``load_history()`` works either way).
    resume=True continues the run in ``out`` from its checkpoint (sim built the same way)."""
    from .runner import OutputOptions, Runner

    opts = OutputOptions(**options)
    text = scene.config_text() if scene is not None else ""
    runner = Runner(sim, out, opts, scene_text=text, scene_name=scene.name if scene is not None else "api",
                    progress=progress, water=scene.water if scene is not None else None, overwrite=overwrite,
                    resume=resume)
    try:
        if resume and steps is None and duration is None:
            runner.summary = runner.run(callback=callback, every=every)
        else:
            runner.summary = runner.run(steps=steps, duration=duration, callback=callback, every=every)
    finally:
        if close:
            runner.close()
    return runner

"""What a run writes, and the small protocol through which force phases (bonds, water) add to it.

Phase output protocol
---------------------
A phase (an object in ``Simulator.phases``) may define any of these; the runner calls only the
ones that exist, at the cadences given in brackets:

``name`` (attribute)
    short identifier used in output paths (default: the class name in lower case).
``output_series(sim) -> {column: (value, unit)}``  [series_interval]
    scalars at this moment, e.g. ``{"broken_bonds": (12, "1"), "broken_points": (40, "1")}``;
    written as ``phases/<name>`` with a leading time column. Columns are fixed by the first call.
``drain_events(sim) -> {table: (records, {field: unit})}``  [series_interval]
    structured numpy records of the events since the previous call (e.g. table ``breakage`` with
    fields step, t, bond, point, mode, x, y, z, sigma, tau); appended to ``events/<table>``.
``energy(sim) -> {term: value}``  [series_interval]
    energy terms [J] added as columns to ``energy/budget`` (e.g. ``bond_elastic``,
    ``bond_dissipated``). Terms are fixed by the first call.
``snapshot_fields(sim) -> {name: (array (N, ...), unit)}``  [snapshot and USD-frame cadence]
    per-element arrays stored in each snapshot. Two names have a meaning for the pictures:
    ``fragment`` (int, connected-component id over intact bonds) and ``damage`` (float in [0, 1],
    fraction of failed bond points touching the element); USD frames and ``dpdem plot`` colour
    elements by damage if present, else by fragment, else by shape.
``display_colors(sim) -> (N, 3) RGB in [0, 1] or None``  [USD-frame cadence]
    overrides the colouring of the USD frames.
``checkpoint_arrays()`` (read by ``Simulator``), ``checkpoint_scalars() -> dict`` and
``restore_scalars(dict)`` (read by dpdem_warp.checkpoint)
    state a restart needs.
``describe() -> dict``  [dpdem info]  counts, e.g. ``{"bonds": 1234, "bond_points": 4936}``.
``water_surface() -> {"z": level}``  a water plane is drawn in the USD at that level.

Structure loads
---------------
Bodies of kind fixed (1) or kinematic (2) are structures. After each step ``state.f[i]`` and
``state.t[i]`` hold the total force [N] and torque [N m] (about the body's COM, world axes) that
all elements exert on body i during that step, evaluated at the configuration at the start of the
step, i.e. at time ``t = (step counter before the step) * dt``. ``LoadRecorder`` copies them
into a device ring buffer inside the step (so it works inside CUDA graphs); the runner drains it
after every block of steps.
"""
from __future__ import annotations

import os
import re

import h5py
import numpy as np
import warp as wp

from .io.results import ResultsWriter

wp.set_module_options({"enable_backward": False})

STATUS_RUNNING, STATUS_COMPLETED, STATUS_INTERRUPTED, STATUS_FAILED = "running", "completed", "interrupted", "failed"


def phase_name(phase, index: int) -> str:
    name = getattr(phase, "name", None) or type(phase).__name__.lower()
    return safe_name(str(name)) or f"phase{index}"


def safe_name(name: str) -> str:
    """A name usable as an HDF5 / USD path component."""
    return re.sub(r"[^A-Za-z0-9_.-]", "_", name).strip(".") or "_"


def structure_ids(model) -> np.ndarray:
    return np.flatnonzero(np.asarray(model.body_kind) != 0).astype(np.int32)


# ------------------------------------------------------------------------------------ loads


@wp.kernel
def _record_loads(f: wp.array(dtype=wp.vec3d), t: wp.array(dtype=wp.vec3d), ids: wp.array(dtype=wp.int32),
                  step: wp.array(dtype=wp.int32), stride: int, cap: int, out: wp.array3d(dtype=wp.float64)):
    k = wp.tid()
    c = step[0]
    if c % stride != 0:
        return
    row = (c / stride) % cap
    i = ids[k]
    fi = f[i]
    ti = t[i]
    for a in range(3):
        out[row, k, a] = fi[a]
        out[row, k, 3 + a] = ti[a]


class LoadRecorder:
    """Force phase that records the loads on structures every ``stride`` steps into a device ring
    buffer of ``cap`` rows; append it last to ``sim.phases`` (after every force phase).
    ``drain(sim)`` returns ``(counters (k,), loads (k, S, 6))`` recorded since the last drain;
    call it at least every ``(cap - 1) * stride`` steps."""

    name = "load_recorder"

    def __init__(self, sim, stride: int = 1, cap: int | None = None):
        self.ids_host = structure_ids(sim.model)
        self.n = len(self.ids_host)
        self.stride = int(stride)
        if cap is None:
            cap = int(np.clip((1 << 21) // max(1, 6 * 8 * self.n), 64, 8192))
        self.cap = int(cap)
        dev = sim.device
        self.ids = wp.array(self.ids_host if self.n else np.zeros(1, np.int32), dtype=wp.int32, device=dev)
        self.buf = wp.zeros((self.cap, max(1, self.n), 6), dtype=wp.float64, device=dev)
        self.next_counter = sim.steps_done  # first step counter not yet drained

    @property
    def max_steps_between_drains(self) -> int:
        return (self.cap - 1) * self.stride

    def apply(self, sim) -> None:
        if self.n:
            wp.launch(_record_loads, self.n, [sim.state.f, sim.state.t, self.ids, sim.step_counter, self.stride,
                                              self.cap, self.buf], device=sim.device)

    def drain(self, sim):
        c0, c1 = self.next_counter, sim.steps_done
        first = -(-c0 // self.stride) * self.stride
        counters = np.arange(first, c1, self.stride, dtype=np.int64)
        self.next_counter = c1
        if not self.n or not len(counters):
            return counters, np.zeros((len(counters), self.n, 6))
        if len(counters) > self.cap:
            raise RuntimeError(f"load buffer overrun: {len(counters)} rows > cap {self.cap}")
        rows = (counters // self.stride) % self.cap
        return counters, self.buf.numpy()[rows][:, : self.n]


# ------------------------------------------------------------------------------------ phases

_PROTOCOL = ("output_series", "drain_events", "energy", "snapshot_fields", "display_colors")


class BondOutputs:
    """The output protocol for a dpdem_warp.bonds.BondPhase that does not implement it itself:
    ``phases/bonds`` (broken_bonds, broken_points, intact_bonds), ``events/breakage`` (the
    phase's breakage log, drained at every series row), ``bond_elastic`` energy, and per-element
    snapshot fields ``damage`` (failed / total bond points of the element's bonds; 0 for an
    element without bonds) and ``fragment`` (connected component over bonds with an intact
    point)."""

    name = "bonds"
    _UNITS = {"time": "s", "step": "1", "bond": "1", "point": "1", "point_index": "1", "body_i": "1", "body_j": "1",
              "mode": "1 (1 tension, 2 shear)", "x": "m", "y": "m", "z": "m", "sigma": "Pa", "tau": "Pa",
              "energy": "J"}

    def __init__(self, phase):
        self.phase = phase
        b = phase.bonds
        self.i, self.j = np.asarray(b.i, np.int64), np.asarray(b.j, np.int64)
        self.points = np.diff(np.asarray(b.pstart, np.int64))
        self.n = phase.model.n_bodies

    def output_series(self, sim):
        c = self.phase.broken_counts()
        return {"broken_bonds": (c["bonds"], "1"), "broken_points": (c["points"], "1"),
                "intact_bonds": (c["intact_bonds"], "1")}

    def drain_events(self, sim):
        e = self.phase.drain(sim)
        if not len(e["step"]):
            return {}
        names = [k for k in self._UNITS if k in e]
        rec = np.zeros(len(e["step"]), dtype=[(k, np.float64 if k in ("time", "x", "y", "z", "sigma", "tau", "energy")
                                               else np.int64) for k in names])
        for k in names:
            rec[k] = e[k]
        return {"breakage": (rec, {k: self._UNITS[k] for k in names})}

    def energy(self, sim):
        if hasattr(self.phase, "elastic_energy"):
            return {"bond_elastic": self.phase.elastic_energy(sim.state)}
        return {}

    def snapshot_fields(self, sim):
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import connected_components

        intact = np.asarray(self.phase.intact(), np.int64)
        failed = self.points - intact
        tot = np.bincount(self.i, self.points, self.n) + np.bincount(self.j, self.points, self.n)
        bad = np.bincount(self.i, failed, self.n) + np.bincount(self.j, failed, self.n)
        damage = np.divide(bad, tot, out=np.zeros(self.n), where=tot > 0)
        keep = intact > 0
        g = coo_matrix((np.ones(int(keep.sum())), (self.i[keep], self.j[keep])), shape=(self.n, self.n))
        _, frag = connected_components(g, directed=False)
        return {"damage": (damage, "1"), "fragment": (frag.astype(np.int32), "1")}


def output_view(phase):
    """The object that answers the output protocol for ``phase``: the phase itself, or an adapter
    (BondOutputs for a BondPhase without the protocol), or None."""
    if any(hasattr(phase, m) for m in _PROTOCOL):
        return phase
    if all(hasattr(phase, m) for m in ("drain", "broken_counts", "intact", "bonds")):
        return BondOutputs(phase)
    return None


# ------------------------------------------------------------------------------------ energy


def quat_rotate_inv(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate world vectors v (N,3) into the body frames of unit quaternions q (N,4) x, y, z, w."""
    u, w = -q[:, :3], q[:, 3:4]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def kinetic_energy(model, s: dict) -> dict:
    """Translational and rotational kinetic energy [J] of the dynamic bodies, and their gravity
    potential −Σ m g·x [J] (zero at the origin); s = state.numpy()."""
    dyn = np.asarray(model.body_kind) == 0
    m = model.mass[dyn]
    v, w = s["v"][dyn], s["w"][dyn]
    wb = quat_rotate_inv(s["q"][dyn], w)
    g = np.asarray(model.gravity, float)
    return {"kinetic_translational": float(0.5 * np.sum(m * np.einsum("ij,ij->i", v, v))),
            "kinetic_rotational": float(0.5 * np.sum(model.inertia_host[dyn] * wb * wb)),
            "potential_gravity": float(-np.sum(m * (s["x"][dyn] @ g)))}


# ------------------------------------------------------------------------------------ colours

_TAB10 = np.array([[0.55, 0.75, 0.95], [0.95, 0.65, 0.35], [0.55, 0.85, 0.55], [0.95, 0.55, 0.55],
                   [0.75, 0.65, 0.90], [0.75, 0.60, 0.50], [0.95, 0.70, 0.85], [0.80, 0.80, 0.80],
                   [0.85, 0.85, 0.45], [0.45, 0.85, 0.90]])
STRUCTURE_COLOR = (0.45, 0.45, 0.5)


def _ramp(x: np.ndarray) -> np.ndarray:
    """Intact (0) white-blue -> broken (1) dark red."""
    x = np.clip(np.nan_to_num(np.asarray(x, float)), 0.0, 1.0)[:, None]
    lo, mid, hi = np.array([0.85, 0.92, 1.0]), np.array([0.98, 0.75, 0.25]), np.array([0.7, 0.05, 0.05])
    return np.where(x < 0.5, lo + (mid - lo) * (2 * x), mid + (hi - mid) * (2 * x - 1))


def body_colors(body_kind, body_shape, fields: dict | None = None, mode: str = "auto") -> np.ndarray:
    """(N,3) RGB: by 'damage' (float in [0,1]), by 'fragment' (int id) or by 'shape'. mode 'auto'
    takes damage if in fields, else fragment, else shape. Structures are grey."""
    fields = fields or {}
    n = len(body_kind)
    if mode == "auto":
        mode = "damage" if "damage" in fields else "fragment" if "fragment" in fields else "shape"
    if mode in ("damage", "fragment") and mode not in fields:
        raise ValueError(f"colour mode '{mode}': the run has no '{mode}' field (phases provide it); use 'shape'")
    if mode == "damage":
        c = _ramp(np.asarray(fields["damage"]).reshape(n))
    elif mode == "fragment":
        ids = np.asarray(fields["fragment"]).reshape(n).astype(np.int64)
        c = _TAB10[(ids * 7919) % len(_TAB10)]
    elif mode == "shape":
        c = _TAB10[np.asarray(body_shape, np.int64) % len(_TAB10)]
    else:
        raise ValueError(f"colour mode '{mode}' must be one of auto, shape, fragment, damage")
    c = np.array(c, dtype=np.float32)
    c[np.asarray(body_kind) != 0] = STRUCTURE_COLOR
    return c


def field_arrays(fields: dict) -> dict:
    """{name: (array, unit)} -> {name: array}."""
    return {k: v[0] if isinstance(v, tuple) else v for k, v in fields.items()}


# ------------------------------------------------------------------------------------ HDF5


class RunResults(ResultsWriter):
    """ResultsWriter plus what a run needs: static model data, status attributes, and reopening
    a file to continue it after a restart (tables cut back to the rows a checkpoint recorded)."""

    @classmethod
    def reopen(cls, path, table_rows: dict, last_step: int, flush_every_s: float = 5.0):
        self = cls.__new__(cls)
        self.path = os.fspath(path)
        self.flush_every_s = float(flush_every_s)
        self._file = h5py.File(self.path, "r+", libver=("v108", "v108"))
        self._tables, self._pending = {}, {}
        found = []
        self._file.visititems(lambda name, obj: found.append((name, obj)) if isinstance(obj, h5py.Dataset)
                              and obj.attrs.get("kind") in ("series", "events") else None)
        for name, ds in found:
            rows = int(table_rows.get(name, 0))
            if rows == 0 and name not in table_rows:
                del self._file[name]  # declared after the checkpoint: declared again when reached
                continue
            ds.resize(rows, axis=0)
            self._tables[name] = (ds.dtype, ds.shape[1:])
        snaps = self._file.get("snapshots")
        if snaps is not None:
            for key in list(snaps):
                if int(snaps[key].attrs["step"]) > last_step:
                    del snaps[key]
        self._flush_file()
        return self

    def has_table(self, path: str) -> bool:
        return path.strip("/") in self._tables

    def table_rows(self) -> dict:
        """Rows written (flushed) per table; call after flush()."""
        return {p: int(self._file[p].shape[0]) for p in self._tables}

    def n_snapshots(self) -> int:
        g = self._file.get("snapshots")
        return 0 if g is None else len(g)

    def set_attrs(self, **attrs) -> None:
        for k, v in attrs.items():
            self._file.attrs[k] = v if not isinstance(v, (list, tuple)) else np.asarray(v)
        self._flush_file()

    def write_model(self, model) -> None:
        """Static data: /model/bodies/* and /model/shapes/<k>/* (what export-usd and plots need)."""
        g = self._file.require_group("model")
        g.attrs["kind"] = "model"
        b = g.require_group("bodies")

        def put(group, name, data, unit, doc):
            ds = group.create_dataset(name, data=data)
            ds.attrs["units"] = unit
            ds.attrs["doc"] = doc

        put(b, "name", np.array(model.body_names, dtype=h5py.string_dtype()), "", "body name")
        put(b, "kind", np.asarray(model.body_kind, np.int32), "", "0 dynamic, 1 fixed, 2 kinematic")
        put(b, "shape", np.asarray(model.body_shape_host, np.int32), "", "index into /model/shapes")
        put(b, "material", model.body_material.numpy(), "", "material index")
        put(b, "mass", np.asarray(model.mass), "kg", "mass")
        put(b, "inertia", np.asarray(model.inertia_host), "kg*m^2", "principal moments, body frame")
        sg = g.require_group("shapes")
        for k, s in enumerate(model.shapes):
            h = sg.require_group(f"{k:05d}")
            h.attrs["name"] = s.name
            h.attrs["radius"] = float(s.radius)
            h.attrs["radius_units"] = "m"
            put(h, "vertices", np.asarray(s.vertices), "m", "base polyhedron vertices, body frame")
            v, t = s.render_mesh()
            put(h, "render_vertices", v, "m", "display mesh of the dilated solid, body frame")
            put(h, "render_triangles", t.astype(np.int32), "", "display mesh triangles")
        self._flush_file()


def read_model(h5: h5py.File) -> dict:
    """The /model group of a results file as plain arrays."""
    b = h5["model/bodies"]
    shapes = []
    for key in sorted(h5["model/shapes"]):
        h = h5["model/shapes"][key]
        shapes.append(dict(name=str(h.attrs["name"]), radius=float(h.attrs["radius"]), vertices=h["vertices"][()],
                           render_vertices=h["render_vertices"][()], render_triangles=h["render_triangles"][()]))
    names = [n.decode() if isinstance(n, bytes) else str(n) for n in b["name"][()]]
    return dict(names=names, kind=b["kind"][()], shape=b["shape"][()], mass=b["mass"][()], shapes=shapes)


# ------------------------------------------------------------------------------------ USD


def usd_layout(body_kind, max_static: int = 256):
    """(instanced body ids, static body ids): fixed bodies become static meshes (unless there are
    more than max_static of them); dynamic and kinematic bodies are instances."""
    kind = np.asarray(body_kind)
    fixed = np.flatnonzero(kind == 1)
    if len(fixed) > max_static:
        return np.arange(len(kind)), np.zeros(0, int)
    return np.flatnonzero(kind != 1), fixed


def open_usd_timeline(path, names, kind, body_shape, meshes, x, q, fps, start_time=0.0, frames_per_chunk=100,
                      title=None, water=None, shape_names=None):
    """A UsdTimelineWriter for a model: one prototype per shape used by the instances, one static
    mesh per fixed body (posed from x, q), a water plane if ``water`` ({'z', 'center', 'size'}).
    ``meshes[k] = (vertices, triangles)`` of shape k. Returns (writer, instanced ids)."""
    from pxr import Sdf, Vt

    from .io.usd_timeline import INSTANCER, UsdTimelineWriter

    inst, static = usd_layout(kind)
    used = np.unique(np.asarray(body_shape)[inst]) if len(inst) else np.zeros(0, int)
    slot = {int(s): k for k, s in enumerate(used)}
    shape_names = shape_names or [f"shape{k}" for k in range(len(meshes))]
    protos = [(f"s{int(s)}_{shape_names[int(s)]}", *meshes[int(s)]) for s in used]
    proto_index = np.array([slot[int(s)] for s in np.asarray(body_shape)[inst]], dtype=np.int32)
    w = UsdTimelineWriter(path, protos, proto_index, fps, start_time=start_time,
                          frames_per_chunk=frames_per_chunk, title=title)
    for i in static:
        v, t = meshes[int(body_shape[i])]
        w.add_static_mesh(f"b{i}_{names[i]}", v, t, color=STRUCTURE_COLOR, position=x[i], orientation_xyzw=q[i])
    if water is not None:
        w.add_water_plane(water["center"], water["size"], z=water.get("z", 0.0))
    prim = w._stage.GetPrimAtPath(INSTANCER)  # instance j is body dpdem:bodyIndex[j]
    prim.CreateAttribute("dpdem:bodyIndex", Sdf.ValueTypeNames.IntArray).Set(
        Vt.IntArray.FromNumpy(np.asarray(inst, np.int32)))
    return w, inst


def water_plane(x: np.ndarray, z: float, pad: float = 0.25) -> dict:
    lo, hi = x[:, :2].min(axis=0), x[:, :2].max(axis=0)
    size = np.maximum(hi - lo, 1.0) * (1 + 2 * pad)
    return {"z": float(z), "center": 0.5 * (lo + hi), "size": size}


def read_usd_frames(root_path, upto_time: float):
    """Yield (time [s], positions, orientations, colours or None) of the frames of a timeline up to
    ``upto_time``; colours only where they change."""
    from pxr import Usd, UsdGeom

    from .io.usd_timeline import INSTANCER

    stage = Usd.Stage.Open(os.fspath(root_path))
    inst = UsdGeom.PointInstancer(stage.GetPrimAtPath(INSTANCER))
    fps = stage.GetTimeCodesPerSecond()
    pos, ori = inst.GetPositionsAttr(), inst.GetOrientationsAttr()
    col = inst.GetPrim().GetAttribute("primvars:displayColor")
    last = None
    for tc in pos.GetTimeSamples():
        t = tc / fps
        if t > upto_time * (1 + 1e-12) + 1e-12:
            break
        c = col.Get(tc) if col and col.HasValue() else None
        c = None if c is None else np.array(c, dtype=np.float32)
        if c is not None and last is not None and np.array_equal(c, last):
            c_out = None
        else:
            c_out = c
        last = c if c is not None else last
        yield t, np.array(pos.Get(tc)), np.array(ori.Get(tc)), c_out


def export_usd(results_path, usd_path=None, every: int = 1, frames_per_chunk: int = 100, color: str = "auto",
               t_min: float | None = None, t_max: float | None = None) -> dict:
    """USD timeline from the snapshots of a results file (every ``every``-th one, within
    [t_min, t_max] s). Frame time codes are snapshot time × fps, fps = 1 / (median snapshot spacing
    × every). Colours: ``color`` as in body_colors (damage / fragment from the snapshot fields).
    Returns {'path', 'frames', 'fps'}."""
    results_path = os.fspath(results_path)
    usd_path = os.fspath(usd_path or os.path.splitext(results_path)[0] + ".usd")
    with h5py.File(results_path, "r") as h5:
        if "model" not in h5:
            raise ValueError(f"'{results_path}' has no /model group (not written by dpdem run?)")
        m = read_model(h5)
        snaps = sorted(h5.get("snapshots", {}).values(), key=lambda g: int(g.attrs["step"]))
        snaps = [g for g in snaps if (t_min is None or g.attrs["time"] >= t_min - 1e-12)
                 and (t_max is None or g.attrs["time"] <= t_max + 1e-12)][:: max(1, int(every))]
        if not snaps:
            raise ValueError(f"'{results_path}' holds no snapshots in the requested range")
        times = np.array([float(g.attrs["time"]) for g in snaps])
        spacing = float(np.median(np.diff(times))) if len(times) > 1 else 1.0
        fps = 1.0 / spacing if spacing > 0 else 1.0
        meshes = [(s["render_vertices"], s["render_triangles"]) for s in m["shapes"]]
        x0, q0 = snaps[0]["positions"][()], snaps[0]["orientations"][()]
        water = None
        if "water_z" in h5.attrs:
            water = water_plane(x0, float(h5.attrs["water_z"]))
        w, ids = open_usd_timeline(usd_path, m["names"], m["kind"], m["shape"], meshes, x0, q0, fps,
                                   start_time=times[0], frames_per_chunk=frames_per_chunk,
                                   title=f"exported from {os.path.basename(results_path)}", water=water,
                                   shape_names=[s["name"] for s in m["shapes"]])
        last = None
        for g in snaps:
            fields = {k: g[k][()] for k in ("damage", "fragment") if k in g}
            c = body_colors(m["kind"], m["shape"], fields, color)
            c_out = None if last is not None and np.array_equal(c, last) else c
            last = c
            w.write_frame(float(g.attrs["time"]), g["positions"][()][ids], g["orientations"][()][ids],
                          colors=None if c_out is None else c_out[ids])
        w.close()
    return {"path": usd_path, "frames": len(snaps), "fps": fps}

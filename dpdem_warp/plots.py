"""Pictures of a run from its results.h5 (matplotlib, Agg backend; no display needed).

- ``plot_loads``: force and moment components on each structure against time;
- ``plot_spectra``: power spectral density of each force component (``scipy.signal.welch``,
  one-sided, mean removed, Hann window), in N^2/Hz against Hz;
- ``plot_energy``: the energy budget columns against time;
- ``plot_field``: top (x-y), side (x-z) or front (y-z) view of the elements at a snapshot, each
  element drawn as its exact silhouette (the projection of a dilated polyhedron is the 2-D hull of
  its projected base vertices grown by the dilation radius), coloured by damage, fragment or shape;
- ``animate_field``: the same as a GIF (matplotlib's PillowWriter) over the snapshots.
"""
from __future__ import annotations

import os
from pathlib import Path

import h5py
import numpy as np

from .outputs import body_colors, read_model

_VIEWS = {"top": (0, 1, "x [m]", "y [m]"), "side": (0, 2, "x [m]", "z [m]"), "front": (1, 2, "y [m]", "z [m]")}


def _mpl():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(plt, fig, path, title: str | None = None) -> str:
    """Lay out, write (PNG at 120 dpi, or by the suffix of path) and close a figure; returns path."""
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return str(path)


def _series(h5, path):
    ds = h5[path]
    cols = [c.decode() if isinstance(c, bytes) else str(c) for c in ds.attrs["columns"]]
    units = ds.attrs["units"]
    units = [units] * len(cols) if isinstance(units, str) else [u.decode() if isinstance(u, bytes) else str(u)
                                                                 for u in units]
    return ds[()], cols, units


def load_series(results) -> dict:
    """{structure: {'t', 'force' (k,3), 'moment' (k,3)}} from a results file."""
    with h5py.File(results, "r") as h5:
        out = {}
        for name in sorted(h5.get("loads", {})):
            a = h5[f"loads/{name}"][()]
            out[name] = {"t": a[:, 0], "force": a[:, 1:4], "moment": a[:, 4:7]}
        return out


def _pick(loads: dict, structures):
    if not structures:
        return loads
    missing = [s for s in structures if s not in loads]
    if missing:
        raise ValueError(f"no structure named {missing} in the results (structures: {sorted(loads)})")
    return {k: loads[k] for k in structures}


def plot_loads(results, path, structures=None) -> str:
    plt = _mpl()
    loads = _pick(load_series(results), structures)
    if not loads:
        raise ValueError(f"'{results}' has no structure loads (the scene has no fixed or kinematic body)")
    fig, axes = plt.subplots(len(loads), 2, figsize=(11, 2.6 * len(loads) + 0.6), squeeze=False, sharex=True)
    for row, (name, d) in enumerate(loads.items()):
        for col, (key, unit) in enumerate((("force", "N"), ("moment", "N m"))):
            ax = axes[row, col]
            for k, c in enumerate("xyz"):
                ax.plot(d["t"], d[key][:, k], lw=0.8, label=f"{'F' if key == 'force' else 'M'}{c}")
            ax.set_ylabel(f"{name}\n{key} [{unit}]")
            ax.grid(alpha=0.3)
            ax.legend(loc="upper right", fontsize=7, ncol=3)
        axes[-1, 0].set_xlabel("t [s]")
        axes[-1, 1].set_xlabel("t [s]")
    return _save(plt, fig, path, "Loads on structures (by the elements, about the structure COM, world axes)")


def spectra(t: np.ndarray, y: np.ndarray, nperseg: int | None = None):
    """(f [Hz], PSD (n_f, ncols) [unit^2/Hz]) of uniformly sampled columns y (k, ncols)."""
    from scipy.signal import welch

    if len(t) < 8:
        raise ValueError(f"{len(t)} load samples are too few for a spectrum (need >= 8)")
    dt = np.diff(t)
    fs = 1.0 / float(np.median(dt))
    if np.max(np.abs(dt - np.median(dt))) > 1e-6 * np.median(dt):
        # resample onto a uniform grid (a run resumed with another load_every)
        tu = np.arange(t[0], t[-1], 1.0 / fs)
        y = np.column_stack([np.interp(tu, t, y[:, k]) for k in range(y.shape[1])])
    nperseg = nperseg or int(min(len(y), max(8, 2 ** int(np.log2(max(8, len(y) // 8))))))
    f, p = welch(y, fs=fs, nperseg=nperseg, axis=0, detrend="constant")
    return f, p


def plot_spectra(results, path, structures=None, nperseg: int | None = None) -> str:
    plt = _mpl()
    loads = _pick(load_series(results), structures)
    if not loads:
        raise ValueError(f"'{results}' has no structure loads")
    fig, axes = plt.subplots(len(loads), 1, figsize=(8, 2.8 * len(loads) + 0.6), squeeze=False)
    for row, (name, d) in enumerate(loads.items()):
        ax = axes[row, 0]
        f, p = spectra(d["t"], d["force"], nperseg)
        drawn = False
        for k, c in enumerate("xyz"):
            if np.any(p[1:, k] > 0):
                ax.loglog(f[1:], p[1:, k], lw=0.8, label=f"F{c}")
                drawn = True
        ax.set_ylabel(f"{name}\nPSD [N$^2$/Hz]")
        ax.grid(alpha=0.3, which="both")
        if drawn:
            ax.legend(fontsize=7)
        else:
            ax.text(0.5, 0.5, "no load (zero force throughout)", transform=ax.transAxes, ha="center")
    axes[-1, 0].set_xlabel("frequency [Hz]")
    return _save(plt, fig, path, "Load spectra (Welch)")


def plot_energy(results, path) -> str:
    plt = _mpl()
    with h5py.File(results, "r") as h5:
        if "energy/budget" not in h5:
            raise ValueError(f"'{results}' has no energy/budget series")
        a, cols, units = _series(h5, "energy/budget")
    fig, ax = plt.subplots(figsize=(8, 4))
    for k, c in enumerate(cols[1:], start=1):
        ax.plot(a[:, 0], a[:, k], lw=1.0 if c != "total" else 1.8, label=c)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("energy [J]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title("Energy budget (dynamic elements; gravity potential relative to z = 0)")
    return _save(plt, fig, path)


# ------------------------------------------------------------------------------------ field


def _rot(q):
    """Rotation matrices (N,3,3) of unit quaternions x, y, z, w."""
    x, y, z, w = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.stack([np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
                     np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
                     np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)], 1)


_N_DIR = 32
_DIRS = np.stack([np.cos(np.linspace(0, 2 * np.pi, _N_DIR, endpoint=False)),
                  np.sin(np.linspace(0, 2 * np.pi, _N_DIR, endpoint=False))], 1)


def silhouettes(model: dict, x: np.ndarray, q: np.ndarray, view: str = "top", ids=None) -> np.ndarray:
    """Projected outline (len(ids), 32, 2) of each body in ``ids`` (default all): for 32 directions
    u, the support point of the projected base vertices plus r u. The projection of a dilated
    polyhedron P ⊕ B_r is proj(P) ⊕ disc_r, so this polygon has its corners on the true outline
    (flat sides are cut by at most r (1 - cos(π/32)) ≈ 0.005 r)."""
    a, b = _VIEWS[view][:2]
    ids = np.arange(len(x)) if ids is None else np.asarray(ids)
    R = _rot(q[ids])
    out = np.zeros((len(ids), _N_DIR, 2))
    shapes = model["shapes"]
    body_shape = np.asarray(model["shape"])[ids]
    for s in np.unique(body_shape):
        sel = np.flatnonzero(body_shape == s)
        v = shapes[s]["vertices"]
        w = (np.einsum("nij,vj->nvi", R[sel], v) + x[ids][sel][:, None, :])[:, :, [a, b]]  # (n, V, 2)
        k = np.argmax(w @ _DIRS.T, axis=1)  # (n, K): supporting vertex per direction
        out[sel] = np.take_along_axis(w, k[:, :, None], axis=1) + shapes[s]["radius"] * _DIRS[None]
    return out


def _snapshot_steps(h5):
    g = h5.get("snapshots")
    if g is None or not len(g):
        raise ValueError("the results hold no snapshots (run with a snapshot_interval)")
    return sorted(((int(s.attrs["step"]), float(s.attrs["time"]), key) for key, s in g.items()))


def _draw(ax, model, snap, view, color, title=None, limits=None):
    from matplotlib.collections import PolyCollection

    x, q = snap["positions"][()], snap["orientations"][()]
    fields = {k: snap[k][()] for k in ("damage", "fragment") if k in snap}
    colors = body_colors(model["kind"], model["shape"], fields, color)
    a, b, xl, yl = _VIEWS[view]
    # structures first, see-through, so that they never hide the ice; then elements far to near
    depth_axis = ({0, 1, 2} - {a, b}).pop()
    depth = x[:, depth_axis] * (1.0 if view == "top" else -1.0)
    is_struct = np.asarray(model["kind"]) != 0
    order = np.lexsort((depth, ~is_struct))
    polys = silhouettes(model, x, q, view, order)
    rgba = np.concatenate([colors[order], np.where(is_struct[order], 0.3, 1.0)[:, None]], axis=1)
    pc = PolyCollection(polys, facecolors=rgba, edgecolors=np.where(is_struct[order, None], [[0.3, 0.3, 0.3, 0.6]],
                                                                    [[0.0, 0.0, 0.0, 1.0]]), linewidths=0.25)
    ax.add_collection(pc)
    ax.set_aspect("equal")
    if limits is None:
        lo, hi = polys.reshape(-1, 2).min(0), polys.reshape(-1, 2).max(0)
        pad = 0.03 * max(hi - lo)
        limits = (lo[0] - pad, hi[0] + pad, lo[1] - pad, hi[1] + pad)
    ax.set_xlim(limits[0], limits[1])
    ax.set_ylim(limits[2], limits[3])
    ax.set_xlabel(xl)
    ax.set_ylabel(yl)
    if title:
        ax.set_title(title, fontsize=9)
    return limits


def _limits(h5, model, view, keys):
    """Axes limits that hold every element at every listed snapshot."""
    a, b = _VIEWS[view][:2]
    lo, hi = np.full(2, np.inf), np.full(2, -np.inf)
    pad = max(s["radius"] + np.abs(s["vertices"]).max() for s in model["shapes"])
    for key in keys:
        x = h5["snapshots"][key]["positions"][()][:, [a, b]]
        lo, hi = np.minimum(lo, x.min(0) - pad), np.maximum(hi, x.max(0) + pad)
    return (lo[0], hi[0], lo[1], hi[1])


def plot_field(results, path, time: float | None = None, view: str = "top", color: str = "auto") -> str:
    """Picture of the elements at the snapshot nearest ``time`` [s] (default the last)."""
    plt = _mpl()
    with h5py.File(results, "r") as h5:
        model = read_model(h5)
        snaps = _snapshot_steps(h5)
        k = len(snaps) - 1 if time is None else int(np.argmin([abs(t - time) for _, t, _ in snaps]))
        step, t, key = snaps[k]
        fig, ax = plt.subplots(figsize=(8, 6))
        _draw(ax, model, h5["snapshots"][key], view, color, f"{view} view, t = {t:.4g} s (step {step})")
        return _save(plt, fig, path)


def animate_field(results, path, view: str = "top", color: str = "auto", fps: float = 10.0,
                  max_frames: int = 200) -> str:
    """GIF of the elements over the snapshots (at most max_frames, evenly picked)."""
    plt = _mpl()
    from matplotlib.animation import PillowWriter

    with h5py.File(results, "r") as h5:
        model = read_model(h5)
        snaps = _snapshot_steps(h5)
        pick = np.unique(np.linspace(0, len(snaps) - 1, min(len(snaps), max_frames)).round().astype(int))
        keys = [snaps[k][2] for k in pick]
        limits = _limits(h5, model, view, keys)
        fig, ax = plt.subplots(figsize=(7, 5.5))
        writer = PillowWriter(fps=fps)
        with writer.saving(fig, str(path), dpi=90):
            for k in pick:
                step, t, key = snaps[k]
                ax.clear()
                _draw(ax, model, h5["snapshots"][key], view, color, f"{view} view, t = {t:.4g} s (step {step})",
                      limits)
                writer.grab_frame()
        plt.close(fig)
    return str(path)


def plot_run(results, out_dir, what=("loads", "spectra", "energy", "field", "animation"), times=None,
             views=("top", "side"), color="auto", structures=None, fps=10.0, max_frames=200) -> list:
    """Every picture asked for, into out_dir; returns the paths written."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    with h5py.File(results, "r") as h5:
        has_loads = "loads" in h5 and len(h5["loads"]) > 0
        snaps = _snapshot_steps(h5) if ("field" in what or "animation" in what) else []
    if "loads" in what and has_loads:
        written.append(plot_loads(results, out / "loads.png", structures))
    if "spectra" in what and has_loads:
        written.append(plot_spectra(results, out / "spectra.png", structures))
    if "energy" in what:
        written.append(plot_energy(results, out / "energy.png"))
    if "field" in what:
        if times is None:
            ts = [snaps[0][1], snaps[len(snaps) // 2][1], snaps[-1][1]]
            times = sorted(set(ts))
        for t in times:
            for v in views:
                written.append(plot_field(results, out / f"field_{v}_t{t:.4g}s.png", t, v, color))
    if "animation" in what:
        written.append(animate_field(results, out / f"field_{views[0]}.gif", views[0], color, fps, max_frames))
    return [os.fspath(p) for p in written]

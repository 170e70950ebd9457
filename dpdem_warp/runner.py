"""Run a simulation with its outputs: HDF5 results, USD timeline, checkpoints, progress, signals.

Files of a run directory (``out``)::

    results.h5        one file per run (dpdem_warp/io/results.py layout, plus /model): loads, energy,
                      phase series, events, snapshots; flushed every ``flush_interval`` s of wall time
    timeline.usd      USD stage (+ timeline_clips/ chunk files), a frame every ``usd_interval``
    checkpoint.h5     last checkpoint (atomic): every ``checkpoint_interval`` s of wall time, at the
                      end of the run, on SIGINT / SIGTERM
    status.json       written (atomically) after every flush: how far the saved outputs reach
    results.xdmf      optional ParaView sidecar of the snapshots

Time-keeping: step s is the state at t = s * dt. Frames, snapshots and series rows at step s show
that state; the load row at t = s * dt is the force evaluated at that state (applied during step
s -> s + 1). On CUDA the cadences are rounded up to whole graph blocks (``sim.block_steps``).

Restart (``resume=True``): the checkpoint is restored, results.h5 is cut back to the rows that the
checkpoint had flushed, snapshots after it are dropped, and the USD timeline is rebuilt from the
old one's frames up to the checkpoint; the run then continues as if never stopped.
"""
from __future__ import annotations

import json
import math
import os
import platform
import shutil
import signal
import sys
import threading
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Callable

import numpy as np

from . import outputs as out_mod
from .checkpoint import CheckpointError, load_checkpoint, restore_checkpoint, save_checkpoint
from .outputs import RunResults

RESULTS, TIMELINE, CHECKPOINT, STATUS, XDMF = "results.h5", "timeline.usd", "checkpoint.h5", "status.json", "results.xdmf"


class RunError(RuntimeError):
    """A run that cannot start (output directory in use, nothing to resume, bad option)."""


def code_version() -> str:
    try:
        from importlib.metadata import version

        return version("dpdem-warp")
    except Exception:  # pragma: no cover
        return "unknown"


def git_commit() -> str:
    import subprocess

    try:
        r = subprocess.run(["git", "rev-parse", "HEAD"], cwd=os.path.dirname(os.path.abspath(__file__)),
                           capture_output=True, text=True, timeout=5)
        if r.returncode == 0:
            dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                                   cwd=os.path.dirname(os.path.abspath(__file__)), capture_output=True, text=True,
                                   timeout=5).stdout.strip()
            return r.stdout.strip() + ("+dirty" if dirty else "")
    except Exception:
        pass
    return "unknown"


@dataclass
class OutputOptions:
    """What a run writes and how often. Intervals in simulated seconds unless noted; None takes the
    default: usd and snapshot intervals = output_interval, series_interval = output_interval / 10."""

    usd: bool = True
    usd_interval: float | None = None
    frames_per_chunk: int = 100
    snapshot_interval: float | None = None
    series_interval: float | None = None
    load_every: int = 1  # steps
    checkpoint_interval: float = 600.0  # wall-clock s
    flush_interval: float = 2.0  # wall-clock s
    xdmf: bool = False
    output_interval: float = 0.05

    @classmethod
    def from_scene(cls, cfg, **overrides) -> "OutputOptions":
        """From a SceneConfig's [output] table and simulation.output_interval; overrides win (None ignored)."""
        from .scene_schema import SCHEMA

        vals = {k: spec.default for k, spec in SCHEMA.get("output", {}).items()}
        vals.update(cfg.tables.get("output") or {})
        vals["output_interval"] = cfg["simulation"]["output_interval"]
        vals.update({k: v for k, v in overrides.items() if v is not None})
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in vals.items() if k in names})

    def validate(self) -> None:
        for name in ("usd_interval", "snapshot_interval", "series_interval", "output_interval", "checkpoint_interval"):
            v = getattr(self, name)
            if v is not None and not (isinstance(v, (int, float)) and v > 0 and math.isfinite(v)):
                raise RunError(f"output option {name}={v!r} must be > 0")
        if not (isinstance(self.load_every, int) and self.load_every >= 1):
            raise RunError(f"output option load_every={self.load_every!r} must be an integer >= 1")
        if not (isinstance(self.frames_per_chunk, int) and self.frames_per_chunk >= 1):
            raise RunError(f"output option frames_per_chunk={self.frames_per_chunk!r} must be an integer >= 1")
        if not self.flush_interval >= 0:
            raise RunError(f"output option flush_interval={self.flush_interval!r} must be >= 0")


@dataclass
class RunSummary:
    status: str  # completed | interrupted | failed
    steps_done: int
    time: float  # simulated [s]
    wall_s: float
    steps_per_s: float
    message: str = ""
    out: str | None = None
    files: dict = field(default_factory=dict)


def _atomic_json(path: Path, data: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=1, default=float))
    os.replace(tmp, path)


def _dedupe(names: list) -> list:
    seen, out = {}, []
    for n in names:
        n = out_mod.safe_name(n)
        k = seen.get(n, 0)
        seen[n] = k + 1
        out.append(n if k == 0 else f"{n}_{k}")
    return out


class Runner:
    """Advance a Simulator with outputs.

    sim: a Simulator (its phases may implement the output protocol of dpdem_warp.outputs);
    out: run directory (None: no files, loads kept in memory); options: OutputOptions;
    scene_text / scene_name / scene_path: stored in the results (the full scene config);
    metadata: extra run metadata (root attributes); progress: tqdm bar (None: when stderr is a
    terminal); resume: continue the run in ``out`` from its checkpoint; overwrite: replace a run
    already in ``out``; water: {'z': level} draws a water plane in the USD (default: from phases
    with ``water_surface()`` or ``model.extras['water']``).

    Use as a context manager or call ``close()``; ``run(...)`` may be called several times.
    """

    def __init__(self, sim, out=None, options: OutputOptions | None = None, scene_text: str = "",
                 scene_name: str = "run", scene_path: str = "", metadata: dict | None = None,
                 progress: bool | None = None, resume: bool = False, overwrite: bool = False,
                 water: dict | None = None):
        self.sim = sim
        self.model = sim.model
        self.options = options or OutputOptions()
        self.options.validate()
        self.out = Path(out) if out is not None else None
        self.scene_text, self.scene_name, self.scene_path = scene_text, scene_name, str(scene_path)
        self.metadata = dict(metadata or {})
        self.progress = progress
        self.status = "created"
        self._stop = None
        self._closed = False
        self._wall = 0.0  # wall seconds spent advancing, over all segments
        self._rate = None  # measured steps/s
        self._last_colors = None
        self._phase_series_cols = {}
        self._energy_cols = None
        self.loads_memory = {} if self.out is None else None
        self._rows_cache = {}

        o, dt = self.options, sim.dt
        block = sim.block_steps if sim.use_graph else 1

        def stride(interval):
            n = max(1, int(round(interval / dt)))
            return int(-(-n // block) * block)

        self.block = block
        self.frame_every = stride(o.usd_interval or o.output_interval)
        self.snap_every = stride(o.snapshot_interval or o.output_interval)
        self.series_every = stride(o.series_interval or 0.1 * o.output_interval)
        self.fps = 1.0 / (self.frame_every * dt)
        sim.phases[:] = [p for p in sim.phases if not isinstance(p, out_mod.LoadRecorder)]  # one per simulator
        self.recorder = out_mod.LoadRecorder(sim, stride=o.load_every)
        if self.recorder.max_steps_between_drains < 2 * sim.block_steps:
            self.recorder = out_mod.LoadRecorder(sim, stride=o.load_every,
                                                 cap=2 * sim.block_steps // o.load_every + 2)
        sim.phases.append(self.recorder)  # last: sees every force phase's contribution
        sim._graph = None
        self.struct_ids = self.recorder.ids_host
        self.struct_names = _dedupe([self.model.body_names[i] for i in self.struct_ids])
        views = [(k, out_mod.output_view(p)) for k, p in enumerate(sim.phases) if p is not self.recorder]
        self.user_phases = [v for _, v in views if v is not None]
        self.counters = dict(next_frame=sim.steps_done, next_snap=sim.steps_done, next_series=sim.steps_done)
        self.target_step = None
        self.water = water if water is not None else self._find_water()
        self.results = None
        self.usd = None
        self.usd_ids = None
        self._usd_frames = 0
        self.resumed_from = None
        if self.out is not None:
            self._prepare_dir(resume, overwrite)

    # ------------------------------------------------------------------ set-up

    def _find_water(self):
        for p in self.user_phases:
            if hasattr(p, "water_surface"):
                return dict(p.water_surface())
        w = self.model.extras.get("water") if isinstance(self.model.extras, dict) else None
        return dict(w) if isinstance(w, dict) else None

    def path(self, name: str) -> Path:
        return self.out / name

    def _prepare_dir(self, resume: bool, overwrite: bool) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        existing = [n for n in (RESULTS, CHECKPOINT, TIMELINE) if self.path(n).exists()]
        if resume:
            self._resume()
            return
        if existing and not overwrite:
            raise RunError(f"'{self.out}' already holds a run ({', '.join(existing)}): pass resume to continue it "
                           "(dpdem run --resume) or overwrite to replace it (--overwrite)")
        for n in (RESULTS, CHECKPOINT, STATUS, XDMF, TIMELINE, CHECKPOINT + ".tmp"):
            if self.path(n).exists():
                self.path(n).unlink()
        for d in ("timeline_clips", ".timeline_prev"):
            shutil.rmtree(self.path(d), ignore_errors=True)
        self._open_results()
        if self.options.usd:
            self._open_usd(start_time=self.sim.time)

    def _run_metadata(self) -> dict:
        import warp as wp

        sim, m = self.sim, self.model
        dev = wp.get_device(sim.device)
        kinds = np.bincount(np.asarray(m.body_kind), minlength=3)
        meta = {
            "code_version": code_version(), "git_commit": git_commit(), "warp_version": wp.config.version,
            "device": str(sim.device), "device_name": getattr(dev, "name", str(dev)),
            "python": platform.python_version(), "host": platform.node(), "command": " ".join(sys.argv),
            "scene_name": self.scene_name, "scene_path": self.scene_path,
            "dt": sim.dt, "dt_units": "s", "dt_stable": sim.dt_stable, "reference_speed": sim.reference_speed,
            "n_bodies": m.n_bodies, "n_dynamic": int(kinds[0]), "n_fixed": int(kinds[1]),
            "n_kinematic": int(kinds[2]), "structures": list(self.struct_names) or [""],
            "phases": [out_mod.phase_name(p, k) for k, p in enumerate(sim.phases) if p is not self.recorder] or [""],
            "output": {k: ("" if v is None else v) for k, v in asdict(self.options).items()},
            "steps": {"frame_every": self.frame_every, "snapshot_every": self.snap_every,
                      "series_every": self.series_every, "load_every": self.options.load_every},
            "loads_convention": "force [N] and torque [N*m] about the structure's COM, world axes, that all "
                                "elements exert on it; row t = s*dt is evaluated at the state of step s",
            "status": out_mod.STATUS_RUNNING,
        }
        if self.water is not None:
            meta["water_z"] = float(self.water.get("z", 0.0))
        meta.update(self.metadata)
        return meta

    def _open_results(self) -> None:
        r = RunResults(self.path(RESULTS), self._run_metadata(), self.scene_text, flush_every_s=math.inf)
        r.write_model(self.model)
        cols, units = ["t", "Fx", "Fy", "Fz", "Mx", "My", "Mz"], ["s", "N", "N", "N", "N*m", "N*m", "N*m"]
        for i, name in zip(self.struct_ids, self.struct_names):
            r.declare_series("loads", name, cols, units)
            a = r._file[f"loads/{name}"].attrs
            a["body_index"] = int(i)
            a["body_kind"] = ["dynamic", "fixed", "kinematic"][int(self.model.body_kind[i])]
            a["reference_point"] = "body centre of mass (moves with kinematic bodies)"
        r.declare_series("run", "progress", ["step", "t", "wall"], ["1", "s", "s"])
        r.flush()
        self.results = r

    def _open_usd(self, start_time: float) -> None:
        m = self.model
        s = self.sim.state.numpy()
        meshes = [sh.render_mesh() for sh in m.shapes]
        water = None
        if self.water is not None:
            water = out_mod.water_plane(s["x"], float(self.water.get("z", 0.0)))
        self.usd, self.usd_ids = out_mod.open_usd_timeline(
            self.path(TIMELINE), m.body_names, m.body_kind, m.body_shape_host, meshes, s["x"], s["q"], self.fps,
            start_time=start_time, frames_per_chunk=self.options.frames_per_chunk,
            title=f"dpdem_warp run of scene '{self.scene_name}'", water=water,
            shape_names=[sh.name for sh in m.shapes])

    def _resume(self) -> None:
        try:
            ckpt = load_checkpoint(self.path(CHECKPOINT))
        except CheckpointError as e:
            raise RunError(f"cannot resume the run in '{self.out}': {e}") from None
        restore_checkpoint(self.sim, ckpt, self.scene_text)
        r = ckpt.runner
        self.resumed_from = ckpt.step
        self.counters = dict(r.get("counters", self.counters))
        self.target_step = r.get("target_step")
        self._wall = float(r.get("wall_s", 0.0))
        self.recorder.next_counter = self.sim.steps_done
        self._saved = (self.sim.steps_done, self.sim.time)
        self._ckpt_step = ckpt.step
        if not self.path(RESULTS).exists():
            raise RunError(f"cannot resume: '{self.path(RESULTS)}' is missing")
        self.results = RunResults.reopen(self.path(RESULTS), r.get("table_rows", {}), ckpt.step,
                                         flush_every_s=math.inf)
        prev = list(np.atleast_1d(self.results._file.attrs.get("resumed_at_step", np.zeros(0, np.int64))))
        self.results.set_attrs(status=out_mod.STATUS_RUNNING, resumed_at_step=np.array(prev + [ckpt.step], np.int64))
        self._phase_series_cols = {k: v for k, v in r.get("phase_series_cols", {}).items()}
        self._energy_cols = r.get("energy_cols")
        if self.options.usd:
            self._resume_usd(self.sim.time)

    def _resume_usd(self, t_ckpt: float) -> None:
        prev = self.path(".timeline_prev")
        old_root, old_clips = self.path(TIMELINE), self.path("timeline_clips")
        if not (prev / TIMELINE).exists():  # a crash during an earlier copy keeps .timeline_prev as the source
            shutil.rmtree(prev, ignore_errors=True)
            if old_root.exists():
                prev.mkdir()
                os.replace(old_root, prev / TIMELINE)
                if old_clips.exists():
                    os.replace(old_clips, prev / "timeline_clips")
        else:
            shutil.rmtree(old_clips, ignore_errors=True)
        frames = list(out_mod.read_usd_frames(prev / TIMELINE, t_ckpt)) if (prev / TIMELINE).exists() else []
        self._open_usd(start_time=frames[0][0] if frames else t_ckpt)
        for t, x, q, c in frames:
            self.usd.write_frame(t, x, q, colors=c)
            self._usd_frames += 1
            if c is not None:
                self._last_colors = c
        shutil.rmtree(prev, ignore_errors=True)

    # ------------------------------------------------------------------ outputs

    def _fields(self) -> dict:
        f = {}
        for p in self.user_phases:
            if hasattr(p, "snapshot_fields"):
                f.update(p.snapshot_fields(self.sim))
        return f

    def _colors(self, fields: dict):
        for p in self.user_phases:
            if hasattr(p, "display_colors"):
                c = p.display_colors(self.sim)
                if c is not None:
                    return np.asarray(c, np.float32)
        return out_mod.body_colors(self.model.body_kind, self.model.body_shape_host, out_mod.field_arrays(fields))

    def _series_row(self, s: dict) -> None:
        sim, t = self.sim, self.sim.time
        e = out_mod.kinetic_energy(self.model, s) if self.results is not None else {}
        for p in self.user_phases:
            if hasattr(p, "energy") and self.results is not None:
                e.update({str(k): float(v) for k, v in p.energy(sim).items()})
        if self._energy_cols is None:
            self._energy_cols = list(e)
        if self.results is not None:
            if not self.results.has_table("energy/budget"):
                cols = ["t"] + self._energy_cols + ["total"]
                self.results.declare_series("energy", "budget", cols, ["s"] + ["J"] * (len(cols) - 1))
            vals = [e.get(k, np.nan) for k in self._energy_cols]
            self.results.append("energy", "budget", [t] + vals + [float(np.nansum(vals))])
        for k, p in enumerate(self.user_phases):
            name = out_mod.phase_name(p, k)
            if hasattr(p, "output_series"):
                row = p.output_series(sim)
                if name not in self._phase_series_cols:
                    self._phase_series_cols[name] = list(row)
                cols = self._phase_series_cols[name]
                if self.results is not None:
                    if not self.results.has_table(f"phases/{name}"):
                        self.results.declare_series("phases", name, ["t"] + cols,
                                                    ["s"] + [str(row[c][1]) for c in cols])
                    self.results.append("phases", name, [t] + [float(row[c][0]) if c in row else np.nan
                                                               for c in cols])
            if hasattr(p, "drain_events"):
                for table, (records, units) in (p.drain_events(sim) or {}).items():
                    if self.results is not None and len(records):
                        self.results.append_events(out_mod.safe_name(table), records, units)

    def _emit(self) -> None:
        sim, c, step = self.sim, self.counters, self.sim.steps_done
        due_series = step >= c["next_series"]
        due_frame = self.usd is not None and step >= c["next_frame"]
        due_snap = self.results is not None and step >= c["next_snap"]
        if not (due_series or due_frame or due_snap):
            return
        s = sim.state.numpy() if (self.results is not None or due_frame) else None
        if due_series:
            self._series_row(s)
        fields = self._fields() if (due_frame or due_snap) else {}
        if due_frame:
            colors = self._colors(fields)
            if self._last_colors is not None and np.array_equal(colors, self._last_colors):
                colors_out = None
            else:
                colors_out = self._last_colors = colors
            ids = self.usd_ids
            self.usd.write_frame(sim.time, s["x"][ids], s["q"][ids],
                                 colors=None if colors_out is None else colors_out[ids])
            self._usd_frames += 1
        if due_snap:
            arrays = {"positions": (s["x"], "m"), "orientations": (s["q"], "1 (quaternion x, y, z, w)"),
                      "velocities": (s["v"], "m/s"), "angular_velocities": (s["w"], "rad/s"),
                      "forces": (s["f"], "N"), "torques": (s["t"], "N*m")}
            arrays.update({k: (np.asarray(v[0]), str(v[1])) for k, v in fields.items()})
            self.results.write_snapshot(step, sim.time, arrays)
        for key, every, due in (("next_series", self.series_every, due_series),
                                ("next_frame", self.frame_every, due_frame), ("next_snap", self.snap_every, due_snap)):
            if due:
                c[key] = (step // every + 1) * every

    def _drain_loads(self) -> None:
        counters, loads = self.recorder.drain(self.sim)
        if not len(counters):
            return
        t = counters * self.sim.dt
        for k, name in enumerate(self.struct_names):
            rows = np.column_stack([t, loads[:, k]])
            if self.results is not None:
                self.results.append("loads", name, rows)
            else:
                self.loads_memory.setdefault(name, []).append(rows)

    def flush(self) -> None:
        """Write every buffered result row to disk and update status.json."""
        if self.results is None:
            return
        self.results.append("run", "progress", [self.sim.steps_done, self.sim.time, self._wall])
        self.results.flush()
        self._saved = (self.sim.steps_done, self.sim.time)
        self._last_flush = time.monotonic()
        self._write_status()

    def _write_status(self, extra: dict | None = None) -> None:
        if self.out is None:
            return
        if self.results is not None and self.results._file.id.valid:
            self._rows_cache = {"tables": self.results.table_rows(), "snapshots": self.results.n_snapshots()}
        st = dict(status=self.status, step=self.sim.steps_done, time=self.sim.time,
                  target_step=self.target_step, saved_step=getattr(self, "_saved", (0, 0.0))[0],
                  saved_time=getattr(self, "_saved", (0, 0.0))[1],
                  tables=self._rows_cache.get("tables", {}), snapshots=self._rows_cache.get("snapshots", 0),
                  usd_frames_written=self._usd_frames,
                  usd_frames_saved=self._usd_frames - self.usd._chunk_frames if self.usd is not None else 0,
                  last_checkpoint_step=getattr(self, "_ckpt_step", None), wall_s=self._wall,
                  steps_per_s=self._rate)
        st.update(extra or {})
        _atomic_json(self.path(STATUS), st)

    def checkpoint(self) -> str | None:
        """Flush the results and write checkpoint.h5 (atomically); returns its path."""
        if self.out is None:
            return None
        self._drain_loads()
        if self.usd is not None and self.usd._chunk is not None:
            self.usd._finish_chunk()  # frames up to the checkpoint must survive a crash (shorter chunk)
        self.flush()
        runner = dict(counters=self.counters, target_step=self.target_step, wall_s=self._wall,
                      table_rows=self.results.table_rows(), fps=self.fps,
                      phase_series_cols=self._phase_series_cols, energy_cols=self._energy_cols)
        p = save_checkpoint(self.path(CHECKPOINT), self.sim, runner, self.scene_text)
        self._ckpt_step = self.sim.steps_done
        self._last_ckpt = time.monotonic()
        self._write_status()
        return p

    # ------------------------------------------------------------------ running

    def _install_signals(self):
        if threading.current_thread() is not threading.main_thread():
            return {}

        def handler(signum, frame):
            if self._stop is not None:
                raise KeyboardInterrupt
            self._stop = signal.Signals(signum).name

        old = {}
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                old[sig] = signal.signal(sig, handler)
            except (ValueError, OSError):  # pragma: no cover
                pass
        return old

    def request_stop(self, reason: str = "requested") -> None:
        """Stop after the current block (from a callback, say); the run ends 'interrupted'."""
        self._stop = reason

    def run(self, steps: int | None = None, duration: float | None = None, until_step: int | None = None,
            until_time: float | None = None, callback: Callable | None = None, every: int | None = None) -> RunSummary:
        """Advance by ``steps`` or ``duration`` [s], or up to ``until_step`` / ``until_time`` [s]
        (one of them; none: up to the target of a resumed run). ``callback(sim)`` runs every
        ``every`` steps. Returns a RunSummary; SimulationError propagates after the outputs are
        flushed and closed (the run's status is then 'failed')."""
        if self._closed:
            raise RunError("runner is closed")
        sim = self.sim
        given = [a is not None for a in (steps, duration, until_step, until_time)]
        if sum(given) > 1:
            raise RunError("give one of steps, duration, until_step, until_time")
        s0 = sim.steps_done
        if steps is not None:
            end = s0 + int(steps)
        elif duration is not None:
            end = s0 + int(math.ceil(duration / sim.dt - 1e-9))
        elif until_step is not None:
            end = int(until_step)
        elif until_time is not None:
            end = int(math.ceil(until_time / sim.dt - 1e-9))
        elif self.target_step is not None:
            end = int(self.target_step)
        else:
            raise RunError("give steps, duration, until_step or until_time")
        if end < s0:
            raise RunError(f"the run is already at step {s0} (t = {sim.time:.6g} s), past the requested end step {end}")
        end = int(-(-end // self.block) * self.block)
        self.target_step = end
        if every is not None and every < 1:
            raise RunError(f"every={every} must be >= 1")
        return self._advance(end, callback, every)

    def _chunk(self) -> int:
        cap = max(self.block, (self.recorder.max_steps_between_drains // self.block) * self.block)
        if self._rate is None:
            n = self.sim.block_steps
        else:
            n = int(self._rate * 0.5)  # about half a second of wall time per chunk
        return int(min(cap, max(self.block, (n // self.block) * self.block)))

    def _advance(self, end: int, callback, every) -> RunSummary:
        from .simulator import SimulationError

        sim = self.sim
        self.status = out_mod.STATUS_RUNNING
        self._stop = None
        now = time.monotonic()
        self._last_flush = getattr(self, "_last_flush", now)
        self._last_ckpt = getattr(self, "_last_ckpt", now)
        self._emit()
        next_cb = sim.steps_done + every if every else None
        old = self._install_signals()
        bar = None
        if self.progress is not False:
            from tqdm import tqdm

            bar = tqdm(total=end, initial=sim.steps_done, unit="step", dynamic_ncols=True, mininterval=0.5,
                       disable=None if self.progress is None else False, file=sys.stderr, leave=True)
        wall0, steps0 = time.perf_counter(), sim.steps_done
        message = ""
        try:
            while sim.steps_done < end and self._stop is None:
                c = self.counters
                nxt = min(end, sim.steps_done + self._chunk())
                for k in ("next_series", "next_frame" if self.usd is not None else None,
                          "next_snap" if self.results is not None else None):
                    if k is not None and c[k] > sim.steps_done:
                        nxt = min(nxt, c[k])
                if next_cb is not None:
                    nxt = min(nxt, next_cb)
                n = max(1, nxt - sim.steps_done)
                t0 = time.perf_counter()
                before = sim.steps_done
                try:
                    sim.run(n)
                finally:
                    self._wall += time.perf_counter() - t0
                done = sim.steps_done - before
                dtw = time.perf_counter() - t0
                if dtw > 0:
                    r = done / dtw
                    self._rate = r if self._rate is None else 0.7 * self._rate + 0.3 * r
                self._drain_loads()
                self._emit()
                if next_cb is not None and sim.steps_done >= next_cb:
                    callback(sim)
                    next_cb += every
                now = time.monotonic()
                if now - self._last_flush >= self.options.flush_interval:
                    self.flush()
                if self.out is not None and now - self._last_ckpt >= self.options.checkpoint_interval:
                    self.checkpoint()
                if bar is not None:
                    bar.update(sim.steps_done - bar.n)
                    saved = getattr(self, "_saved", (0, 0.0))[1]
                    bar.set_postfix_str(f"t={sim.time:.4g}/{end * sim.dt:.4g} s, saved to {saved:.4g} s",
                                        refresh=False)
            if self._stop is not None and sim.steps_done < end:
                self.status = out_mod.STATUS_INTERRUPTED
                message = f"stopped by {self._stop} at step {sim.steps_done} (t = {sim.time:.6g} s)"
            else:
                self.status = out_mod.STATUS_COMPLETED
            if self.out is not None:
                self.checkpoint()
                if self.status == out_mod.STATUS_INTERRUPTED:
                    message += f"; checkpoint written, continue with --resume (dpdem run ... --out {self.out} --resume)"
                    self.close()
        except SimulationError as e:
            self.status = out_mod.STATUS_FAILED
            message = str(e)
            self._finish_failed(message)
            raise
        except BaseException as e:  # KeyboardInterrupt (second Ctrl-C), bugs: keep what was written
            self.status = out_mod.STATUS_FAILED
            self._finish_failed(f"{type(e).__name__}: {e}")
            raise
        finally:
            for sig, h in old.items():
                signal.signal(sig, h)
            if bar is not None:
                bar.close()
        wall = time.perf_counter() - wall0
        return RunSummary(self.status, sim.steps_done, sim.time, wall,
                          (sim.steps_done - steps0) / wall if wall > 0 else float("nan"), message,
                          str(self.out) if self.out is not None else None, self.files())

    def _finish_failed(self, message: str) -> None:
        try:
            self._drain_loads()
        except Exception:
            pass
        try:
            self.close(message=message)
        except Exception:  # pragma: no cover - keep the original error
            pass

    def files(self) -> dict:
        if self.out is None:
            return {}
        names = {"results": RESULTS, "checkpoint": CHECKPOINT, "usd": TIMELINE, "status": STATUS, "xdmf": XDMF}
        return {k: str(self.path(v)) for k, v in names.items() if self.path(v).exists()}

    def close(self, message: str = "") -> None:
        """Flush and close every output file; status 'completed' unless the run failed or stopped."""
        if self._closed:
            return
        self._closed = True
        if self.status in ("created", out_mod.STATUS_RUNNING):
            self.status = out_mod.STATUS_COMPLETED if self.target_step is not None and \
                self.sim.steps_done >= self.target_step else out_mod.STATUS_INTERRUPTED
        if self.usd is not None:
            self.usd.close()
        if self.results is not None:
            self.results.append("run", "progress", [self.sim.steps_done, self.sim.time, self._wall])
            self.results.set_attrs(status=self.status, status_message=message, steps_done=self.sim.steps_done,
                                   end_time=self.sim.time, wall_s=self._wall)
            self.results.flush()
            self._saved = (self.sim.steps_done, self.sim.time)
            self.results.close()
            if self.options.xdmf:
                from .io.xdmf import write_xdmf

                write_xdmf(self.path(RESULTS), self.path(XDMF))
        if self.out is not None:
            self._write_status({"message": message})
        sys.stdout.flush()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # ------------------------------------------------------------------ reading back

    def load_history(self) -> dict:
        """{structure name: {'t' (k,), 'force' (k,3), 'moment' (k,3)}} of the loads recorded so far."""
        self._drain_loads()
        out = {}
        for name in self.struct_names:
            if self.results is not None and not self._closed:
                self.results.flush()
                a = self.results._file[f"loads/{name}"][()]
            elif self.results is not None:
                from .io.results import open_results

                with open_results(self.path(RESULTS)) as r:
                    a = r.get_series(f"loads/{name}").data
            else:
                blocks = self.loads_memory.get(name, [])
                a = np.concatenate(blocks) if blocks else np.zeros((0, 7))
            out[name] = {"t": a[:, 0], "force": a[:, 1:4], "moment": a[:, 4:7]}
        return out


# ------------------------------------------------------------------------------------ scenes


def resolve_device(device: str | None) -> str:
    import warp as wp

    if device in (None, "auto"):
        return "cuda:0" if wp.get_cuda_device_count() > 0 else "cpu"
    if device.startswith("cuda") and wp.get_cuda_device_count() == 0:
        raise RunError(f"device '{device}' asked for, but no CUDA device is available (use --device cpu)")
    try:
        wp.get_device(device)
    except Exception:
        raise RunError(f"unknown device '{device}' (allowed: auto, cpu, cuda, cuda:N)") from None
    return device


def build_simulator(cfg, device: str = "cpu", **sim_overrides):
    """(Simulator, build kwargs) of a validated SceneConfig on ``device``."""
    from .scene import build_scene
    from .simulator import Simulator

    model, state, kwargs = build_scene(cfg, device)
    kwargs.update({k: v for k, v in sim_overrides.items() if v is not None})
    return Simulator(model, state, **kwargs), kwargs


def end_step_of(sim, cfg=None, steps: int | None = None, duration: float | None = None) -> int:
    """The run's last step: ``steps`` (total), else ``duration`` (total simulated time [s]), else the
    scene's simulation.duration."""
    if steps is not None:
        if steps < 0:
            raise RunError(f"--steps={steps} must be >= 0")
        return int(steps)
    if duration is None:
        duration = cfg["simulation"]["duration"]
    if not duration > 0:
        raise RunError(f"--duration={duration} s must be > 0")
    return int(math.ceil(duration / sim.dt - 1e-9))


def run_scene(scene, out, device: str | None = "auto", steps: int | None = None, duration: float | None = None,
              resume: bool = False, overwrite: bool = False, progress: bool | None = None,
              callback: Callable | None = None, every: int | None = None, **output_overrides) -> RunSummary:
    """Load a scene file (or a SceneConfig), run it to ``steps`` / ``duration`` (totals from t = 0;
    default the scene's duration) writing into ``out``; ``resume`` continues the run there."""
    from .scene import load_scene

    cfg = load_scene(scene) if isinstance(scene, (str, os.PathLike)) else scene
    options = OutputOptions.from_scene(cfg, **output_overrides)
    options.validate()
    device = resolve_device(device)
    sim, _ = build_simulator(cfg, device)
    runner = Runner(sim, out, options, scene_text=cfg.text, scene_name=cfg["scene"]["name"], scene_path=cfg.path,
                    progress=progress, resume=resume, overwrite=overwrite)
    with runner:
        if resume and steps is None and duration is None and runner.target_step is not None:
            end = runner.target_step
        else:
            end = end_step_of(sim, cfg, steps, duration)
        summary = runner.run(until_step=max(end, sim.steps_done), callback=callback, every=every)
    summary.files = runner.files()
    return summary


def device_bytes(sim) -> int:
    """Bytes of device memory held by the simulator's arrays (every wp.array reachable from it)."""
    import warp as wp

    seen, total = set(), 0
    stack = [sim]
    while stack:
        o = stack.pop()
        if id(o) in seen or o is None or isinstance(o, (str, bytes, int, float, bool, np.ndarray, type)):
            continue
        seen.add(id(o))
        if isinstance(o, wp.array):
            total += int(o.capacity or 0)
            continue
        if isinstance(o, wp.HashGrid):
            total += 16 * int(getattr(sim.model, "n_bodies", 0)) + 8 * int(np.prod(getattr(sim.collision, "grid_dims", (1,))))
            continue
        if isinstance(o, dict):
            stack.extend(o.values())
        elif isinstance(o, (list, tuple)):
            stack.extend(o)
        elif hasattr(o, "_cls") and hasattr(o._cls, "vars"):  # warp struct instance
            stack.extend(getattr(o, k) for k in o._cls.vars)
        elif hasattr(o, "__dict__") and type(o).__module__.startswith("dpdem_warp"):
            stack.extend(vars(o).values())
    return total


def scene_info(cfg, device: str | None = "auto", probe_steps: int | None = None, probe_seconds: float = 2.0) -> dict:
    """Counts, time step, memory estimate and a timed probe of a scene (no output written)."""
    device = resolve_device(device)
    t0 = time.perf_counter()
    sim, _ = build_simulator(cfg, device)
    build_s = time.perf_counter() - t0
    m = sim.model
    kinds = np.bincount(np.asarray(m.body_kind), minlength=3)
    n_steps = end_step_of(sim, cfg)
    info = {"scene": cfg["scene"]["name"], "device": device, "bodies": int(m.n_bodies),
            "dynamic": int(kinds[0]), "fixed": int(kinds[1]), "kinematic": int(kinds[2]),
            "shapes": len(m.shapes), "materials": len(m.materials.materials),
            "bonds": 0, "dt_stable": sim.dt_stable, "dt": sim.dt, "duration": n_steps * sim.dt, "steps": n_steps,
            "device_memory_bytes": device_bytes(sim), "build_s": build_s}
    for k, p in enumerate(sim.phases):
        if hasattr(p, "describe"):
            info.update(p.describe())
        elif hasattr(p, "n_bonds") and hasattr(p, "n_points"):  # dpdem_warp.bonds.BondPhase
            info["bonds"] = info.get("bonds", 0) + int(p.n_bonds)
            info["bond_points"] = info.get("bond_points", 0) + int(p.n_points)
    # timed probe: one block warms up (kernel load/compile), then time whole blocks
    import warp as wp

    sim.run(sim.block_steps)
    wp.synchronize_device(device)
    steps, t0 = 0, time.perf_counter()
    limit = probe_steps if probe_steps is not None else 10 ** 9
    while steps < limit and (probe_steps is not None or time.perf_counter() - t0 < probe_seconds):
        sim.run(sim.block_steps)
        steps += sim.block_steps
    wp.synchronize_device(device)
    dt_wall = time.perf_counter() - t0
    rate = steps / dt_wall if dt_wall > 0 else float("nan")
    info.update(probe_steps=steps, probe_wall_s=dt_wall, steps_per_s=rate,
                expected_wall_s=n_steps / rate if rate > 0 else float("nan"))
    o = OutputOptions.from_scene(cfg)
    frame_bytes = 20 * m.n_bodies
    n_frames = n_steps * sim.dt / (o.usd_interval or o.output_interval) + 1
    n_snaps = n_steps * sim.dt / (o.snapshot_interval or o.output_interval) + 1
    info["output_bytes_estimate"] = int(o.usd * n_frames * frame_bytes + n_snaps * 160 * m.n_bodies
                                        + n_steps / o.load_every * 56 * len(out_mod.structure_ids(m)))
    return info

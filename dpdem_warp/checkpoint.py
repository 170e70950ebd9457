"""Checkpoints: the whole simulator state in one HDF5 file, written atomically.

Layout of ``checkpoint.h5``::

    /                 attrs: format, format_version, created_utc, warp_version, device,
                      scene_sha256 (of the scene text), scene_config (the text itself),
                      runner (JSON: the runner's counters, see dpdem_warp.runner)
    /arrays/<name>    every array of Simulator.checkpoint_arrays() (state/x, contact/..., phase<k>/...)
                      as numpy, bit for bit
    /scalars          attrs: Simulator.checkpoint_scalars() (steps_done, parity, dt)
    /phase_scalars/<k> attrs: checkpoint_scalars() of phase k, where it has them

Atomic: written to ``<path>.tmp``, fsynced, then renamed over ``<path>`` (POSIX rename is atomic),
so a crash at any moment leaves either the previous checkpoint or the new one, never a torn file.

Restart: build the same scene again (same device kind), ``restore_checkpoint(sim, load_checkpoint(p))``.
On the CPU the continued run is bit-identical to an uninterrupted one (every array a step reads is
restored exactly and the CPU backend is sequential); on CUDA the float atomics' order varies, so it
agrees to rounding, like two uninterrupted CUDA runs.
"""
from __future__ import annotations

import datetime
import hashlib
import json
import os
from dataclasses import dataclass, field

import h5py
import numpy as np
import warp as wp

FORMAT = "dpdem_warp.checkpoint"
FORMAT_VERSION = 6  # 2: the edge-pair work list held each pair's item range (contact/edge_work/item_*);
# 3: it does not (the pair's tally that replaced it is zero between steps, so it is not stored);
# 4: a pair's edge entries are a list (contact/history*/e_head, e_next), not a range (e_start, e_count);
# 5: the kept sub-contact list has the edge pairs that may cross (contact/edge_work/may_cross, live_*, kept, ...)
# 6: the step counter holds the step in progress and the steps done (solver/step_counter [2]), and
#    the motion check's flags are stored (contact/rebuild, contact/skin_used): the last step's
#    integration raised them


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be read or does not fit the simulator."""


def scene_hash(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()


@dataclass
class Checkpoint:
    arrays: dict  # name -> numpy array
    scalars: dict  # Simulator.checkpoint_scalars()
    phase_scalars: dict = field(default_factory=dict)  # phase index -> dict
    runner: dict = field(default_factory=dict)  # the runner's counters
    scene_sha256: str = ""
    scene_config: str = ""
    meta: dict = field(default_factory=dict)

    @property
    def step(self) -> int:
        return int(self.scalars["steps_done"])


def _fsync_dir(path: str) -> None:
    try:
        fd = os.open(os.path.dirname(os.path.abspath(path)) or ".", os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def save_checkpoint(path, sim, runner: dict | None = None, scene_text: str = "") -> str:
    """Write the simulator's state (and the runner's counters) to ``path`` atomically."""
    path = os.fspath(path)
    tmp = path + ".tmp"
    arrays = {name: a.numpy() for name, a in sim.checkpoint_arrays().items()}
    with h5py.File(tmp, "w", libver=("v108", "v108")) as f:
        f.attrs["format"] = FORMAT
        f.attrs["format_version"] = FORMAT_VERSION
        f.attrs["created_utc"] = datetime.datetime.now(datetime.timezone.utc).isoformat()
        f.attrs["warp_version"] = wp.config.version
        f.attrs["device"] = str(sim.device)
        f.attrs["scene_sha256"] = scene_hash(scene_text)
        f.attrs["scene_config"] = scene_text
        f.attrs["runner"] = json.dumps(runner or {})
        g = f.create_group("arrays")
        for name, a in arrays.items():
            g.create_dataset(name, data=a)
        s = f.create_group("scalars")
        for k, v in sim.checkpoint_scalars().items():
            s.attrs[k] = v
        ps = f.create_group("phase_scalars")
        for k, p in enumerate(sim.phases):
            if hasattr(p, "checkpoint_scalars"):
                h = ps.create_group(str(k))
                for key, v in p.checkpoint_scalars().items():
                    h.attrs[key] = v
        f.flush()
        os.fsync(f.id.get_vfd_handle())
    os.replace(tmp, path)
    _fsync_dir(path)
    return path


def _py(v):
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, bytes):
        return v.decode()
    return v


def load_checkpoint(path) -> Checkpoint:
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise CheckpointError(f"no checkpoint at '{path}'")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise CheckpointError(f"checkpoint '{path}' cannot be read: {e}") from None
    with f:
        if f.attrs.get("format") != FORMAT:
            raise CheckpointError(f"'{path}' is not a dpdem_warp checkpoint")
        if int(f.attrs["format_version"]) != FORMAT_VERSION:
            age = "newer" if int(f.attrs["format_version"]) > FORMAT_VERSION else "older"
            raise CheckpointError(f"'{path}' has format version {f.attrs['format_version']}, {age} than "
                                  f"this code's ({FORMAT_VERSION}): restart it with the version that wrote it")
        arrays = {}
        f["arrays"].visititems(lambda n, o: arrays.__setitem__(n, o[()]) if isinstance(o, h5py.Dataset) else None)
        scalars = {k: _py(v) for k, v in f["scalars"].attrs.items()}
        phase_scalars = {int(k): {a: _py(v) for a, v in g.attrs.items()} for k, g in f["phase_scalars"].items()}
        meta = {k: _py(v) for k, v in f.attrs.items() if k not in ("runner", "scene_config")}
        return Checkpoint(arrays, scalars, phase_scalars, json.loads(f.attrs["runner"]),
                          str(f.attrs["scene_sha256"]), str(f.attrs["scene_config"]), meta)


def restore_checkpoint(sim, ckpt: Checkpoint, scene_text: str | None = None) -> None:
    """Load ``ckpt`` into ``sim`` (built from the same scene). ``scene_text`` given: refuse a
    checkpoint written from another scene text."""
    if scene_text is not None and ckpt.scene_sha256 and ckpt.scene_sha256 != scene_hash(scene_text):
        raise CheckpointError("the checkpoint was written from a different scene file (its text changed); "
                              "restore it with the scene it was written from")
    dt = float(ckpt.scalars.get("dt", sim.dt))
    if dt != sim.dt:
        raise CheckpointError(f"checkpoint dt={dt!r} s differs from this simulator's dt={sim.dt!r} s")
    from .simulator import SimulationError

    try:
        sim.restore(ckpt.arrays, ckpt.scalars)
    except SimulationError as e:
        raise CheckpointError(str(e)) from None
    for k, p in enumerate(sim.phases):
        if k in ckpt.phase_scalars and hasattr(p, "restore_scalars"):
            p.restore_scalars(ckpt.phase_scalars[k])

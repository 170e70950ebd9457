"""ResultsWriter / open_results: schema, units, round trip, SIGKILL safety, XDMF."""

import os
import signal
import subprocess
import sys
import textwrap
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import h5py
import numpy as np
import pytest

from dpdem_warp.io.results import ResultsWriter, open_results
from dpdem_warp.io.xdmf import write_xdmf

REPO = Path(__file__).resolve().parents[1]
SCENE = '[scene]\nname = "cone"\n\n[ice]\nthickness = 0.5  # m\n'
META = {"code_version": "0.1.0", "device": "cpu", "dt": 1e-5, "n_bodies": 3,
        "solver": {"substeps": 4, "gravity": [0.0, 0.0, -9.81]}, "tags": ["a", "b"]}
FORCE_COLS = ["t", "Fx", "Fy", "Fz", "Mx", "My", "Mz"]
FORCE_UNITS = ["s", "N", "N", "N", "N*m", "N*m", "N*m"]
EVENT = np.dtype([("t", "f8"), ("bond", "i8"), ("mode", "i4"), ("x", "f8"), ("sigma", "f8")])
EVENT_UNITS = {"t": "s", "bond": "1", "mode": "1", "x": "m", "sigma": "Pa"}


def _write(path):
    rng = np.random.default_rng(0)
    force = rng.normal(size=(25, 7))
    events = np.zeros(4, EVENT)
    events["t"], events["bond"], events["sigma"] = [0.1, 0.2, 0.3, 0.4], [7, 3, 9, 1], 1e6
    pos = rng.normal(size=(3, 3))
    with ResultsWriter(path, META, SCENE, flush_every_s=1e9) as w:
        w.declare_series("loads/cone", "force", FORCE_COLS, FORCE_UNITS)
        w.declare_series("energy", "kinetic", ["t", "E"], "SI", dtype=np.float32)
        buf = force[:10].copy()
        w.append("loads/cone", "force", buf)
        buf[:] = 0.0  # the writer must have copied the rows
        w.append("loads/cone", "force", force[10])
        w.append("loads/cone", "force", force[11:])
        w.append("energy", "kinetic", [[0.0, 1.5], [0.1, 2.5]])
        w.append_events("breakage", events[:1], units=EVENT_UNITS)
        w.append_events("breakage", events[1:])
        w.write_snapshot(123, 0.5, {"positions": (pos, "m"), "fragment": (np.arange(3), "1"),
                                    "stress": (np.zeros((3, 3, 3)), "Pa"),
                                    "orientation": (np.tile([0.0, 0, 0, 1], (3, 1)), "1"),
                                    "broken": (np.zeros(3, bool), "1")})
        w.write_snapshot(40, 0.2, {"positions": (pos - 1.0, "m")})
    return force, events, pos


def test_schema_units_and_metadata(tmp_path):
    path = tmp_path / "run.h5"
    _write(path)
    with h5py.File(path, "r") as f:
        assert f.attrs["format"] == "dpdem_warp.results"
        assert f.attrs["scene_config"] == SCENE
        assert f.attrs["solver.substeps"] == 4
        np.testing.assert_array_equal(f.attrs["solver.gravity"], [0.0, 0.0, -9.81])
        ds = f["loads/cone/force"]
        assert ds.chunks is not None and ds.maxshape == (None, 7)
        assert list(ds.attrs["columns"]) == FORCE_COLS and list(ds.attrs["units"]) == FORCE_UNITS
        assert f["energy/kinetic"].attrs["units"] == "SI"
        assert f["events/breakage"].maxshape == (None,)
        assert list(f["events/breakage"].attrs["units"]) == [EVENT_UNITS[n] for n in EVENT.names]
        snap = f["snapshots/000123"]
        assert (snap.attrs["step"], snap.attrs["time"]) == (123, 0.5)
        assert all("units" in d.attrs for d in snap.values())
    with open_results(path) as r:
        assert r.scene_config == SCENE
        assert r.metadata["dt"] == 1e-5 and r.metadata["device"] == "cpu"
        assert r.metadata["tags"] == ["a", "b"] and r.metadata["n_bodies"] == 3
    with pytest.raises(TypeError):
        ResultsWriter(tmp_path / "bad.h5", {"x": None}, SCENE)


def test_round_trip(tmp_path):
    path = tmp_path / "run.h5"
    force, events, pos = _write(path)
    with open_results(path) as r:
        assert r.series() == ["energy/kinetic", "loads/cone/force"]
        table = r.get_series("loads/cone/force")
        np.testing.assert_array_equal(table.data, force)
        assert table.columns == FORCE_COLS and table.units == FORCE_UNITS
        np.testing.assert_array_equal(table.column("Mz"), force[:, 6])
        energy = r.get_series("energy/kinetic")
        assert energy.data.dtype == np.float32 and energy.units == ["SI", "SI"]
        assert r.events() == ["breakage"]
        ev = r.get_events("breakage")
        np.testing.assert_array_equal(ev.data, events)
        assert ev.units == [EVENT_UNITS[n] for n in EVENT.names]
        assert r.snapshots() == [(40, 0.2), (123, 0.5)]
        snap = r.get_snapshot(123)
        np.testing.assert_array_equal(snap["positions"][0], pos)
        assert snap["positions"][1] == "m" and snap["fragment"][1] == "1"


def test_bad_input_rejected(tmp_path):
    with ResultsWriter(tmp_path / "r.h5", META, SCENE) as w:
        w.declare_series("loads/cone", "force", FORCE_COLS, FORCE_UNITS)
        with pytest.raises(ValueError):
            w.append("loads/cone", "force", np.zeros((2, 6)))
        with pytest.raises(KeyError):
            w.append("loads/cone", "torque", np.zeros((2, 7)))
        with pytest.raises(ValueError):
            w.append_events("breakage", np.zeros(1, EVENT))  # no units on first call
        with pytest.raises(ValueError):
            w.declare_series("x", "y", ["a", "b"], ["m"])


CHILD = textwrap.dedent("""
    import sys, time
    import numpy as np
    from dpdem_warp.io.results import ResultsWriter
    path, mode = sys.argv[1], sys.argv[2]
    w = ResultsWriter(path, {"n_bodies": 4}, "[scene]\\n", flush_every_s=0.2 if mode == "timed" else 1e9)
    w.declare_series("loads/cone", "force", ["t", "Fx"], ["s", "N"])
    w.write_snapshot(0, 0.0, {"positions": (np.zeros((4, 3)), "m")})
    ev = np.dtype([("t", "f8"), ("bond", "i8")])
    i = 0
    while True:
        w.append("loads/cone", "force", [[i, 2.0 * i]])
        w.append_events("breakage", np.array([(0.5 * i, i)], ev), units=["s", "1"])
        i += 1
        if mode == "timed":
            print(i, flush=True)  # i rows appended so far
        elif i % 50 == 0:
            w.flush()
            print(i, flush=True)  # i rows flushed
        time.sleep(0.001)
""")


def _run_and_kill(path, mode, stop):
    """Start the appending child, read its markers until ``stop(marker, t)``, SIGKILL it."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))
    child = subprocess.Popen([sys.executable, "-c", CHILD, str(path), mode], stdout=subprocess.PIPE,
                             text=True, env=env)
    try:
        marker = None
        for line in child.stdout:
            marker = int(line)
            if stop(marker, time.monotonic()):
                break
        assert child.poll() is None, "child must still be appending when killed"
        child.send_signal(signal.SIGKILL)
    finally:
        child.kill()
        child.wait()
    assert child.returncode == -signal.SIGKILL
    return marker


def _check_prefix(path, n_min):
    with open_results(path) as r:
        force = r.get_series("loads/cone/force").data
        events = r.get_events("breakage").data
        assert r.snapshots() == [(0, 0.0)] and r.metadata["n_bodies"] == 4
    # each table holds a prefix of what was appended (a timed flush may fall
    # between the force and the event append of one iteration)
    assert len(force) >= n_min and len(events) >= n_min
    i = np.arange(len(force))
    np.testing.assert_array_equal(force, np.stack([i, 2.0 * i], axis=1))
    np.testing.assert_array_equal(events["bond"], np.arange(len(events)))
    return len(force), len(events)


def test_sigkill_after_explicit_flush(tmp_path):
    path = tmp_path / "killed.h5"
    marker = _run_and_kill(path, "explicit", lambda m, t: m >= 150)
    n_force, n_events = _check_prefix(path, marker)
    # exactly the flushed rows: the file is untouched between flushes
    assert n_force == n_events and n_force % 50 == 0


def test_sigkill_timed_flush(tmp_path):
    """Rows appended more than flush_every_s (0.2 s) before the kill are on disk."""
    path = tmp_path / "killed_timed.h5"
    seen = {}

    def stop(marker, t):
        if marker == 20:
            seen["t"] = t
        return "t" in seen and t - seen["t"] > 1.0

    _run_and_kill(path, "timed", stop)
    _check_prefix(path, 20)


def test_xdmf_sidecar(tmp_path):
    path = tmp_path / "run.h5"
    _write(path)
    xdmf = write_xdmf(path)
    grids = ET.parse(xdmf).getroot().findall("./Domain/Grid/Grid")
    assert [float(g.find("Time").get("Value")) for g in grids] == [0.2, 0.5]
    with h5py.File(path, "r") as f:
        for grid in grids:
            for item in grid.iter("DataItem"):
                ref, dataset = item.text.split(":")
                assert ref == "run.h5"
                assert " ".join(map(str, f[dataset].shape)) == item.get("Dimensions")
        names = {a.get("Name"): a.get("AttributeType") for a in grids[1].iter("Attribute")}
        assert names == {"fragment": "Scalar", "stress": "Tensor", "orientation": "Vector"}

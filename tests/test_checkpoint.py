"""Checkpoints: exact round trip, atomic write, refusal of a foreign checkpoint, and a restart in a
new Simulator that continues a run bit for bit on the CPU."""
from pathlib import Path

import h5py
import numpy as np
import pytest

from dpdem_warp.checkpoint import (FORMAT_VERSION, CheckpointError, load_checkpoint, restore_checkpoint,
                                   save_checkpoint, scene_hash)
from dpdem_warp.runner import build_simulator
from dpdem_warp.scene import load_scene, parse_scene

TINY = Path(__file__).parent / "scenes" / "tiny.toml"


@pytest.fixture(scope="module")
def cfg():
    return load_scene(TINY)


def _arrays(sim):
    return {k: a.numpy() for k, a in sim.checkpoint_arrays().items()}


def test_round_trip_is_exact_and_atomic(cfg, tmp_path):
    sim, _ = build_simulator(cfg, "cpu")
    sim.run(37)
    path = tmp_path / "ck.h5"
    save_checkpoint(path, sim, {"counters": {"next_frame": 50}}, cfg.text)
    assert not (tmp_path / "ck.h5.tmp").exists()
    ck = load_checkpoint(path)
    mine = _arrays(sim)
    assert set(ck.arrays) == set(mine)
    for k, a in mine.items():
        assert ck.arrays[k].dtype == a.dtype and np.array_equal(ck.arrays[k], a), k
    assert ck.step == 37 and ck.scalars["dt"] == sim.dt
    assert ck.runner == {"counters": {"next_frame": 50}}
    assert ck.scene_sha256 == scene_hash(cfg.text) and ck.scene_config == cfg.text
    # a second save replaces the file in one rename; an old reader's view stays whole
    sim.run(3)
    save_checkpoint(path, sim, {}, cfg.text)
    assert load_checkpoint(path).step == 40


def test_bit_identical_restart_in_a_new_simulator(cfg, tmp_path):
    n, m = 70, 90  # N + M straight vs N, checkpoint, fresh simulator, restore, M
    straight, _ = build_simulator(cfg, "cpu")
    straight.run(n + m)
    first, _ = build_simulator(cfg, "cpu")
    first.run(n)
    save_checkpoint(tmp_path / "ck.h5", first, {}, cfg.text)
    del first
    second, _ = build_simulator(cfg, "cpu")
    restore_checkpoint(second, load_checkpoint(tmp_path / "ck.h5"), cfg.text)
    assert second.steps_done == n
    second.run(m)
    a, b = _arrays(straight), _arrays(second)
    for k in a:
        assert np.array_equal(a[k], b[k]), f"{k} differs after the restart"
    assert np.abs(a["state/f"]).max() > 0  # the scene had contacts: the test exercises history too


def test_refuses_other_scene_dt_and_garbage(cfg, tmp_path):
    sim, _ = build_simulator(cfg, "cpu")
    save_checkpoint(tmp_path / "ck.h5", sim, {}, cfg.text)
    ck = load_checkpoint(tmp_path / "ck.h5")
    with pytest.raises(CheckpointError, match="different scene"):
        restore_checkpoint(sim, ck, cfg.text + "\n# edited\n")
    other = parse_scene(cfg.text.replace("dt = 1.0e-4", "dt = 5.0e-5"), "other.toml")
    sim2, _ = build_simulator(other, "cpu")
    with pytest.raises(CheckpointError, match="dt="):
        restore_checkpoint(sim2, ck)
    fewer = parse_scene(cfg.text.replace("count = 12", "count = 11"), "fewer.toml")
    sim3, _ = build_simulator(fewer, "cpu")
    with pytest.raises(CheckpointError, match="shape"):
        restore_checkpoint(sim3, ck)
    (tmp_path / "junk.h5").write_bytes(b"not hdf5")
    with pytest.raises(CheckpointError, match="cannot be read"):
        load_checkpoint(tmp_path / "junk.h5")
    with h5py.File(tmp_path / "other.h5", "w") as f:
        f.attrs["format"] = "something else"
    with pytest.raises(CheckpointError, match="not a dpdem_warp checkpoint"):
        load_checkpoint(tmp_path / "other.h5")
    with pytest.raises(CheckpointError, match="no checkpoint"):
        load_checkpoint(tmp_path / "missing.h5")
    # another format version (3 dropped the edge-pair item ranges of 2): refused by name, either way
    for version, age in ((FORMAT_VERSION - 1, "older"), (FORMAT_VERSION + 1, "newer")):
        with h5py.File(tmp_path / "ck.h5", "r+") as f:
            f.attrs["format_version"] = version
        with pytest.raises(CheckpointError, match=f"format version {version}, {age}"):
            load_checkpoint(tmp_path / "ck.h5")


class _CountingPhase:
    """A phase with host-side state: checkpoint_scalars / restore_scalars are round-tripped."""

    name = "counter"

    def __init__(self):
        self.calls = 0

    def apply(self, sim):
        self.calls += 1

    def checkpoint_scalars(self):
        return {"calls": self.calls}

    def restore_scalars(self, d):
        self.calls = int(d["calls"])


def test_phase_scalars_round_trip(cfg, tmp_path):
    sim, _ = build_simulator(cfg, "cpu", phases=[_CountingPhase()])
    sim.run(12)
    save_checkpoint(tmp_path / "ck.h5", sim, {}, cfg.text)
    sim2, _ = build_simulator(cfg, "cpu", phases=[_CountingPhase()])
    restore_checkpoint(sim2, load_checkpoint(tmp_path / "ck.h5"))
    assert sim2.phases[0].calls == 12

"""The dpdem command: every sub-command on the tiny scene, input errors that name key and line,
Ctrl-C writing a checkpoint, and the exit codes."""
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
from pxr import Usd, UsdGeom

from dpdem_warp import cli

TINY = Path(__file__).parent / "scenes" / "tiny.toml"
ROOT = Path(__file__).parent.parent


def dpdem(*args):
    return cli.main([str(a) for a in args])


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "tiny"
    assert dpdem("run", TINY, "--out", out, "--device", "cpu", "--no-progress") == 0
    return out


def test_run_writes_the_run_directory(run_dir, capsys):
    for name in ("results.h5", "timeline.usd", "checkpoint.h5", "status.json"):
        assert (run_dir / name).is_file(), name
    st = json.loads((run_dir / "status.json").read_text())
    assert st["status"] == "completed" and st["step"] == 200 and st["saved_step"] == 200
    with h5py.File(run_dir / "results.h5") as f:
        assert f.attrs["status"] == "completed" and f["loads/floor"].shape == (200, 7)
    # a second run into the same folder is refused unless --overwrite or --resume
    assert dpdem("run", TINY, "--out", run_dir, "--device", "cpu", "--no-progress") == 2
    err = capsys.readouterr().err
    assert "--resume" in err and "--overwrite" in err


def test_resume_extends_and_overwrite_replaces(tmp_path, capsys):
    out = tmp_path / "r"
    assert dpdem("run", TINY, "--out", out, "--steps", 100, "--device", "cpu", "--no-progress") == 0
    assert dpdem("run", TINY, "--out", out, "--duration", 0.015, "--resume", "--no-usd", "--device", "cpu",
                 "--no-progress") == 0
    assert "step 150" in capsys.readouterr().out
    with h5py.File(out / "results.h5") as f:
        assert f["loads/floor"].shape[0] == 150 and list(f.attrs["resumed_at_step"]) == [100]
    assert dpdem("run", TINY, "--out", out, "--steps", 20, "--overwrite", "--device", "cpu", "--no-progress") == 0
    with h5py.File(out / "results.h5") as f:
        assert f["loads/floor"].shape[0] == 20 and "resumed_at_step" not in f.attrs


def test_info(capsys):
    assert dpdem("info", TINY, "--device", "cpu", "--json", "--probe-seconds", 0.2) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["bodies"] == 18 and info["dynamic"] == 12 and info["fixed"] == 5 and info["kinematic"] == 1
    assert info["dt"] == 1e-4 and info["dt_stable"] > info["dt"] and info["steps"] == 200
    assert info["device_memory_bytes"] > 0 and info["steps_per_s"] > 0 and info["expected_wall_s"] > 0
    assert "bonds" in info
    assert dpdem("info", TINY, "--device", "cpu", "--probe-seconds", 0.1) == 0
    text = capsys.readouterr().out
    assert "stable limit" in text and "expected wall" in text


def test_export_usd(run_dir, tmp_path, capsys):
    usd = tmp_path / "exported.usd"
    assert dpdem("export-usd", run_dir, "--out", usd) == 0
    assert "5 frames" in capsys.readouterr().out
    stage = Usd.Stage.Open(str(usd))
    inst = UsdGeom.PointInstancer(stage.GetPrimAtPath("/World/Ice"))
    assert inst.GetPositionsAttr().GetTimeSamples() == [0.0, 1.0, 2.0, 3.0, 4.0]
    ids = np.array(inst.GetPrim().GetAttribute("dpdem:bodyIndex").Get())
    with h5py.File(run_dir / "results.h5") as f:
        x = f["snapshots/000150/positions"][()]
    np.testing.assert_allclose(np.array(inst.GetPositionsAttr().Get(3.0)), x[ids], atol=1e-6)
    assert stage.GetPrimAtPath("/World/Structure/b0_floor").IsA(UsdGeom.Mesh)


def test_plot(run_dir, tmp_path, capsys):
    from PIL import Image

    out = tmp_path / "plots"
    assert dpdem("plot", run_dir, "--out", out, "--times", 0.0, 0.02, "--max-frames", 4) == 0
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted(["loads.png", "spectra.png", "energy.png", "field_top_t0s.png", "field_side_t0s.png",
                            "field_top_t0.02s.png", "field_side_t0.02s.png", "field_top.gif"])
    gif = Image.open(out / "field_top.gif")
    assert gif.n_frames == 4
    assert dpdem("plot", run_dir, "--out", out, "--what", "loads", "--structure", "nope") == 2
    assert "no structure named" in capsys.readouterr().err


@pytest.mark.parametrize("edit, words", [
    (("young = 5.0e6", "young = 5.0e6\nyoungs = 1"), ["unknown key 'youngs'", "tiny.toml:", "[[materials]] #1"]),
    (("restitution = 0.5", "restitution = 1.5"), ["restitution=1.5", "out of range", "(0, 1]"]),
    (("frames_per_chunk = 2", "frames_per_chunk = 0"), ["frames_per_chunk=0", "out of range", ">= 1"]),
    (("[pour]", "[pourr]"), ["unknown table [pourr]"]),
    (("count = 12", "count = = 12"), ["TOML syntax error"]),
])
def test_bad_scene_fails_naming_key_and_line(tmp_path, capsys, edit, words):
    text = TINY.read_text().replace(*edit, 1)
    bad = tmp_path / "tiny.toml"
    bad.write_text(text)
    assert dpdem("run", bad, "--out", tmp_path / "o", "--device", "cpu") == 2
    err = capsys.readouterr().err
    for w in words:
        assert w in err, (w, err)
    if "unknown key" in words[0] or "out of range" in " ".join(words):
        key = words[0].split("'")[1] if "'" in words[0] else words[0].split("=")[0]
        line = next(n for n, s in enumerate(text.splitlines(), 1) if s.strip().startswith(key))
        assert f"tiny.toml:{line}:" in err
    assert not (tmp_path / "o").exists()  # failed before any work


def test_missing_scene_and_bad_options(tmp_path, capsys):
    assert dpdem("run", tmp_path / "none.toml") == 2
    assert "not found" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        dpdem("run", TINY, "--steps", "-3")
    assert e.value.code == 2
    assert "must be >= 0" in capsys.readouterr().err
    assert dpdem("run", TINY, "--out", tmp_path / "o", "--resume", "--device", "cpu") == 2
    assert "cannot resume" in capsys.readouterr().err
    assert dpdem("run", TINY, "--out", tmp_path / "o", "--device", "cuda:7") == 2


def test_simulation_failure_exits_1(monkeypatch, capsys, tmp_path):
    from dpdem_warp import runner
    from dpdem_warp.simulator import SimulationError

    def boom(*a, **k):
        raise SimulationError("non-finite position or velocity of body 3 ('grain_2') at step 41; reduce dt")

    monkeypatch.setattr(runner, "run_scene", boom)
    assert dpdem("run", TINY, "--out", tmp_path / "o", "--device", "cpu") == 1
    err = capsys.readouterr().err
    assert "body 3" in err and "step 41" in err


def test_schema(capsys):
    assert dpdem("schema") == 0
    out = capsys.readouterr().out
    assert "#### `[simulation]`" in out and "#### `[output]`" in out and "| `dt` |" in out


def test_ctrl_c_writes_checkpoint_and_resume_continues(tmp_path):
    out = tmp_path / "long"
    cmd = [sys.executable, "-m", "dpdem_warp.cli", "run", str(TINY), "--out", str(out), "--device", "cpu",
           "--steps", "100000000", "--flush-interval", "0.05", "--no-progress"]
    p = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 60
    while time.time() < deadline:
        try:
            if json.loads((out / "status.json").read_text())["step"] > 300:
                break
        except (FileNotFoundError, json.JSONDecodeError, KeyError):
            pass
        time.sleep(0.1)
    p.send_signal(signal.SIGINT)
    stdout, stderr = p.communicate(timeout=60)
    assert p.returncode == 130, stderr
    assert "interrupted" in stdout and "--resume" in stderr
    st = json.loads((out / "status.json").read_text())
    assert st["status"] == "interrupted" and st["last_checkpoint_step"] == st["step"] == st["saved_step"]
    with h5py.File(out / "results.h5") as f:
        assert f.attrs["status"] == "interrupted"
        assert f["loads/floor"].shape[0] == st["step"]
    assert Usd.Stage.Open(str(out / "timeline.usd"))
    step = st["step"]
    assert cli.main(["run", str(TINY), "--out", str(out), "--device", "cpu", "--resume", "--steps", str(step + 60),
                     "--no-progress"]) == 0
    with h5py.File(out / "results.h5") as f:
        assert f.attrs["status"] == "completed" and f["loads/floor"].shape[0] == step + 60
        t = f["loads/floor"][:, 0]
        assert np.allclose(np.diff(t), 1e-4)


def test_readme_scene_reference_is_generated_from_the_schema():
    """README's scene reference is scene_schema.markdown(); regenerate with `dpdem schema --update README.md`."""
    text = (ROOT / "README.md").read_text()
    assert cli.schema_section() in text, "README.md scene reference is stale: run `dpdem schema --update README.md`"

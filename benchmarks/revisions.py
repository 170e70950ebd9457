"""Time several revisions of the package in one run: each version's baseline measured in the same
run, on the same machine, interleaved (timings on the shared GPU machines are only comparable so).

    python benchmarks/revisions.py stage 9639188 worktree      # here: package trees in .gpu/pk/<name>
    python benchmarks/revisions.py run --rounds 2 --out /tmp/r --pack $OUT/r.tgz 9639188 worktree -- \\
        bench_pour.py --device cuda:0 --sizes 1e6 --warmup 30 --out {out}   # on the GPU machine

`stage` writes, for each git revision, `git archive REV dpdem_warp kernels` laid out as installed
(kernels/ as dpdem_warp/kernels); `worktree` stages the working tree as it is. The trees go under
.gpu/pk (git-ignored), which a device call carries. `run` runs the benchmark script of this
checkout (the same options for every version) once per revision and round, in the order rev1,
rev2, ..., rev1, rev2, ..., with that revision's tree first on PYTHONPATH; `{out}` in the script's
arguments becomes OUT/<name>_r<round>.json, and the run's whole output OUT/<name>_r<round>.log. It
prints each run's last lines (the benchmark's table) and the revision each came from. `--pack`
rewrites a gzipped tar of OUT after every run: a device call returns at most 8 files, so keep OUT
outside $OUT and the tar inside it, and a call cut short still returns the runs done.
"""
from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
STAGE = ROOT / ".gpu" / "pk"


def stage(revs: list[str]) -> None:
    """Package trees of the revisions under .gpu/pk/<rev> (<rev> as given)."""
    for rev in revs:
        dst = STAGE / rev
        shutil.rmtree(dst, ignore_errors=True)
        dst.mkdir(parents=True)
        if rev == "worktree":
            shutil.copytree(ROOT / "dpdem_warp", dst / "dpdem_warp", ignore=shutil.ignore_patterns("__pycache__"))
            shutil.copytree(ROOT / "kernels", dst / "dpdem_warp" / "kernels",
                            ignore=shutil.ignore_patterns("__pycache__"))
        else:
            with tempfile.TemporaryFile() as tar:
                subprocess.run(["git", "-C", str(ROOT), "archive", rev, "dpdem_warp", "kernels"], stdout=tar, check=True)
                tar.seek(0)
                with tarfile.open(fileobj=tar) as t:
                    t.extractall(dst, filter="data")
            (dst / "kernels").rename(dst / "dpdem_warp" / "kernels")
        print(f"staged {rev} in {dst.relative_to(ROOT)}")


def pack(folder: Path, archive: Path) -> None:
    """folder as a gzipped tar at archive, written then renamed (a kill leaves the last whole one)."""
    partial = archive.with_name(archive.name + ".partial")
    with tarfile.open(partial, "w:gz") as t:
        t.add(folder, arcname=folder.name)
    partial.replace(archive)


def run(revs: list[str], rounds: int, out: Path, script: list[str], timeout: float, archive: Path | None = None) -> int:
    """The benchmark once per revision and round, interleaved, each run's output kept beside its
    JSON (<rev>_r<round>.log); with an archive, the folder is packed there after every run (a
    device call returns at most 8 files: keep the folder outside $OUT and the archive in it).
    Returns the number of failed runs."""
    if not script or "{out}" not in " ".join(script):
        raise SystemExit("give the benchmark after `--`, with {out} where its JSON path goes")
    missing = [r for r in revs if not (STAGE / r / "dpdem_warp").is_dir()]
    if missing:
        raise SystemExit(f"not staged: {missing} (run `revisions.py stage` here first)")
    out.mkdir(parents=True, exist_ok=True)
    failed = 0
    for k in range(1, rounds + 1):
        for rev in revs:
            target = out / f"{rev}_r{k}.json"
            args = [a.replace("{out}", str(target)) for a in script]
            env = dict(os.environ)
            env["PYTHONPATH"] = os.pathsep.join([str(STAGE / rev)] + [p for p in [env.get("PYTHONPATH")] if p])
            try:
                res = subprocess.run([sys.executable, *args], cwd=Path(__file__).parent, env=env, timeout=timeout,
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
                code, text = res.returncode, res.stdout
            except subprocess.TimeoutExpired as err:  # its partial output may come as bytes
                code = "timeout"
                text = err.stdout.decode() if isinstance(err.stdout, bytes) else (err.stdout or "")
            failed += code != 0
            (out / f"{rev}_r{k}.log").write_text(text)
            print(f"--- {rev} round {k}: exit {code}")
            print("\n".join(text.strip().splitlines()[-8:]))
            if archive is not None:
                pack(out, archive)
    return failed


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("stage", help="package trees of git revisions (or 'worktree') into .gpu/pk")
    s.add_argument("revs", nargs="+")
    r = sub.add_parser("run", help="run a benchmark of this checkout against each staged revision")
    r.add_argument("--rounds", type=int, default=1)
    r.add_argument("--out", type=Path, required=True, help="folder of the JSON results")
    r.add_argument("--timeout", type=float, default=300.0, help="seconds per run")
    r.add_argument("--pack", type=Path, default=None, help="gzipped tar of --out, rewritten after every run")
    r.add_argument("revs", nargs="+")
    argv = sys.argv[1:]
    script = []
    if "--" in argv:
        i = argv.index("--")
        argv, script = argv[:i], argv[i + 1:]
    args = ap.parse_args(argv)
    if args.cmd == "stage":
        stage(args.revs)
    else:
        sys.exit(1 if run(args.revs, args.rounds, args.out, script, args.timeout, args.pack) else 0)


if __name__ == "__main__":
    main()

"""Registers, stack frame and spills of the CUDA kernels, without a GPU.

Compiles the kernel modules to PTX for one architecture with Warp's ahead-of-time compiler (NVRTC,
bundled with warp-lang), then assembles each with ``ptxas -v`` (CUDA toolkit, must be on PATH)
and prints, per kernel: registers per thread, stack frame, spill stores/loads, the resident
threads per SM of a one-wave looping launch at that register count (dpdem_warp.launching.wave_shape),
and, with cuobjdump on PATH, its SASS instructions (the code its warps fetch).
A high register count and spills mean few resident warps, so a long per-thread narrow phase is
latency-bound on the GPU; this is the quick check of a kernel change when no GPU is at hand.

    python benchmarks/kernel_resources.py                      # sm_90 (H100/H200), all modules
    python benchmarks/kernel_resources.py --modules contact --json out.json
    python benchmarks/kernel_resources.py --modules contact --cubin cubins   # + cubins with line info
"""
from __future__ import annotations

import argparse
import importlib
import json
import re
import shutil
import subprocess
import tempfile
from pathlib import Path

import warp as wp

import dpdem_warp  # named in the output: the copy compiled (the script's folder, not the checkout, is on sys.path)
from dpdem_warp.launching import wave_shape

MODULES = ["contact", "contact_candidates", "pair_cull", "broad_phase", "bond", "integration", "block_control"]


def wave_threads_per_sm(registers: int) -> int:
    """Threads an SM holds at once in a looping launch of a kernel of that register count, in
    the blocks dpdem_warp.launching.wave gives it."""
    block, blocks = wave_shape(registers)
    return block * blocks


def sass_sizes(cubin: Path, cuobjdump: str) -> dict[str, int]:
    """SASS instructions of each function of a cubin (cuobjdump -sass): the code a warp's
    instruction fetch walks through (a kernel's inlined calls included; a function compiled
    apart, such as a noinline one, counted as its own)."""
    res = subprocess.run([cuobjdump, "-sass", str(cubin)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    sizes, name = {}, None
    for line in res.stdout.splitlines():
        m = re.search(r"Function : (\S+)", line)
        if m:
            name = m.group(1)
            sizes[name] = 0
        elif name is not None and re.search(r"/\*[0-9a-f]{4,}\*/", line):
            sizes[name] += 1
    return sizes


def ptx_resources(ptx: Path, arch: int, ptxas: str, cuobjdump: str | None = None) -> list[dict]:
    """ptxas -v of one PTX file: one dict per entry function (with its SASS instructions when
    cuobjdump is given)."""
    text = ptx.read_bytes().replace(b"\0", b"").decode()
    # NVRTC may emit a newer PTX ISA than the local ptxas knows (Warp 1.19's: 9.4); the kernels use
    # no newer features. 9.0 is CUDA 13.0's; at 8.0 a kernel's parameters were held to 4,352 bytes,
    # which the planes pass's structs passed on 2026-12-14 (4,420; the limit is 32,764 since PTX 8.1)
    text = re.sub(r"^\.version \d+\.\d+", ".version 9.0", text, count=1, flags=re.M)
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / "k.ptx"
        src.write_text(text)
        res = subprocess.run([ptxas, "-v", f"-arch=sm_{arch}", str(src), "-o", str(Path(tmp) / "k.cubin")],
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        if res.returncode != 0:
            raise RuntimeError(f"ptxas failed on {ptx.name}: {res.stdout.strip()[-500:]}")
        sizes = sass_sizes(Path(tmp) / "k.cubin", cuobjdump) if cuobjdump else {}
    props, kernels, name = {}, [], None
    for line in res.stdout.splitlines():
        m = re.search(r"Compiling entry function '(\w+)'", line)
        if m:
            kernels.append(dict(entry=m.group(1)))
        m = re.search(r"Function properties for (\S+)", line)
        if m:
            name = m.group(1)
        m = re.search(r"(\d+) bytes stack frame, (\d+) bytes spill stores, (\d+) bytes spill loads", line)
        if m and name is not None:
            props[name] = tuple(int(g) for g in m.groups())
        m = re.search(r"Used (\d+) registers(?:.*?(\d+) bytes cumulative stack size)?", line)
        if m and kernels:
            kernels[-1].update(registers=int(m.group(1)), cumulative_stack_bytes=int(m.group(2) or 0))
    out = []
    for k in kernels:
        if not k["entry"].endswith("_cuda_kernel_forward"):
            continue
        own = props.get(k["entry"], (0, 0, 0))
        regs = k.get("registers", 0)
        out.append(dict(kernel=re.sub(r"_[0-9a-f]{8}_cuda_kernel_forward$", "", k["entry"]), registers=regs,
                        stack_bytes=k.get("cumulative_stack_bytes", own[0]), spill_stores=own[1], spill_loads=own[2],
                        resident_threads_per_sm=wave_threads_per_sm(regs), sass_instructions=sizes.get(k["entry"])))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--arch", type=int, default=90)
    ap.add_argument("--modules", nargs="+", default=MODULES, choices=MODULES)
    ap.add_argument("--json", default=None)
    ap.add_argument("--cubin", type=Path, default=None,
                    help="also write each module's cubin, compiled by NVRTC with line information, into this folder: "
                         "the code a GPU run of the same Warp loads (with wp.config.lineinfo), for `nvdisasm -gi` and "
                         "benchmarks/sass_summary.py --lines")
    args = ap.parse_args()
    ptxas = shutil.which("ptxas")
    if ptxas is None:
        raise SystemExit("ptxas not found on PATH (it comes with the CUDA toolkit)")
    cuobjdump = shutil.which("cuobjdump")  # optional: the SASS column (CUDA toolkit, or the nvidia-cuda-cuobjdump wheel)
    wp.config.quiet = True
    wp.init()
    if args.cubin is not None:
        wp.config.lineinfo = True
        for name in args.modules:
            mod = importlib.import_module(f"dpdem_warp.kernels.{name}")
            for path in wp.compile_aot_module(mod, arch=args.arch, module_dir=args.cubin / name, use_ptx=False):
                print(f"cubin: {path}")
        wp.config.lineinfo = False
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.modules:
            mod = importlib.import_module(f"dpdem_warp.kernels.{name}")
            for path in wp.compile_aot_module(mod, arch=args.arch, module_dir=Path(tmp) / name, use_ptx=True):
                for k in ptx_resources(Path(path), args.arch, ptxas, cuobjdump):
                    rows.append(dict(module=name, **k))
    print(f"\nCUDA kernel resources, sm_{args.arch}, Warp {wp.__version__} (NVRTC PTX, {ptxas}), "
          f"dpdem_warp from {Path(dpdem_warp.__file__).parent}")
    print(f"{'module':12s} {'kernel':28s} {'regs':>5s} {'stack B':>8s} {'spill st':>9s} {'spill ld':>9s} {'threads/SM':>10s} "
          f"{'SASS':>6s}")
    for r in rows:
        sass = r.get("sass_instructions")
        print(f"{r['module']:12s} {r['kernel']:28s} {r.get('registers', 0):5d} {r.get('stack_bytes', 0):8d} "
              f"{r.get('spill_stores', 0):9d} {r.get('spill_loads', 0):9d} {r.get('resident_threads_per_sm', 0):10d} "
              f"{'-' if sass is None else sass:>6}")
    if args.json:
        Path(args.json).write_text(json.dumps(dict(arch=args.arch, warp=wp.__version__, ptxas=ptxas, kernels=rows),
                                              indent=1))


if __name__ == "__main__":
    main()

"""Where a CUDA kernel's instructions go, from Nsight Compute's SASS source page (CSV).

    ncu -i prof.ncu-rep --page source --csv --print-source sass > sass.csv
    python benchmarks/sass_summary.py sass.csv [--json out.json]

Per kernel: warp-level instructions executed, the opcodes that execute most, and each subroutine
reached by CALL.REL (from its first instruction to its RET) with its share of the executed
instructions and its calls. On sm_90 the float64 division's slow path (zero, denormal or
out-of-range operands) and the float64 pow's logarithm are such subroutines; in the fifteenth
session they were 21 % and 4 % of the edge force kernel (docs/model-notes.md).
"""
from __future__ import annotations

import argparse
import collections
import csv
import json
import re
from pathlib import Path


def _count(text: str) -> float:
    try:
        return float(text.replace(",", ""))
    except ValueError:
        return 0.0


def kernels(path: Path) -> dict[str, list[dict]]:
    """Instructions of each kernel in the CSV: dicts of its columns, in address order."""
    out, name, header = {}, None, None
    for row in csv.reader(path.open()):
        if not row:
            continue
        if row[0] == "Kernel Name":
            name, header = re.sub(r"_[0-9a-f]{8}_cuda_kernel_forward$", "", row[1]), None
            out[name] = []
        elif row[0] == "Address":
            header = row
        elif header and name:
            out[name].append(dict(zip(header, row)))
    return out


def opcode(sass: str) -> str:
    words = sass.split()
    if words and words[0].startswith("@"):
        words = words[1:]
    return words[0].split(".")[0] if words else ""


def summary(instructions: list[dict], top: int = 8) -> dict:
    executed = [_count(i.get("Instructions Executed", "0")) for i in instructions]
    total = sum(executed)
    by_op = collections.Counter()
    for i, n in zip(instructions, executed):
        by_op[opcode(i["Source"])] += n
    at = {i["Address"]: k for k, i in enumerate(instructions)}
    calls = collections.Counter()
    for i, n in zip(instructions, executed):
        words = i["Source"].split()
        if "CALL.REL.NOINC" in words and n > 0:
            calls[words[-1]] += n
    subs = []
    for target, n_calls in calls.items():
        k = at.get(target)
        if k is None:
            continue
        end = k
        while end < len(instructions) - 1 and "RET" not in instructions[end]["Source"]:
            end += 1
        inside = sum(executed[k:end + 1])
        subs.append(dict(address=target, length=end - k + 1, calls=int(n_calls), executed=int(inside),
                         share=inside / total if total else 0.0))
    subs.sort(key=lambda s: -s["executed"])
    return dict(executed=int(total), static=len(instructions),
                top_opcodes={op: int(n) for op, n in by_op.most_common(top)}, subroutines=subs)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("csv", type=Path)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    result = {name: summary(ins) for name, ins in kernels(args.csv).items()}
    for name, s in result.items():
        print(f"{name}: {s['executed']:,} warp instructions executed ({s['static']} in the code)")
        print("  most executed: " + ", ".join(f"{op} {n:,}" for op, n in s["top_opcodes"].items()))
        for sub in s["subroutines"]:
            print(f"  subroutine at {sub['address']} ({sub['length']} instructions): {sub['calls']:,} calls, "
                  f"{sub['executed']:,} executed, {100 * sub['share']:.1f} %")
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()

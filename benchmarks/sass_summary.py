"""Where a CUDA kernel's instructions go, from Nsight Compute's SASS source page (CSV).

    ncu -i prof.ncu-rep --page source --csv --print-source sass > sass.csv
    python benchmarks/sass_summary.py sass.csv [--json out.json]
    python benchmarks/sass_summary.py sass.csv --lines contact.sass   # + shares per function

Per kernel: warp-level instructions executed, the opcodes that execute most, and each subroutine
reached by CALL.REL (from its first instruction to its RET) with its share of the executed
instructions and its calls. On sm_90 the float64 division's slow path (zero, denormal or
out-of-range operands) and the float64 pow's logarithm are such subroutines; in the fifteenth
session they were 21 % and 4 % of the edge force kernel (docs/model-notes.md).

With the source page's warp-state samples (ncu --section SourceCounters), --lines also gives
each function's share of the samples: where the kernel's warps spent their time, stalls included.

--lines: the disassembly with line information of the same code (`nvdisasm -gi -c` of the cubin
that `benchmarks/kernel_resources.py --cubin DIR` writes for the profiled revision; nvdisasm comes
with the CUDA toolkit, or the nvidia-cuda-nvdisasm wheel). Its instructions must be the profiled
ones, opcode for opcode; each then counts for the innermost project function (Python source)
it was inlined from. Library code without line information of its own (the math library's
division and pow, the native snippets) lands on the nearest line before it.
"""
from __future__ import annotations

import argparse
import ast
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


def subroutine_spans(instructions: list[dict]) -> dict[str, tuple[int, int, float]]:
    """Per CALL.REL target that runs: (first, last instruction index, warp-level calls)."""
    at = {i["Address"]: k for k, i in enumerate(instructions)}
    calls = collections.Counter()
    for i in instructions:
        words = i["Source"].split()
        n = _count(i.get("Instructions Executed", "0"))
        if "CALL.REL.NOINC" in words and n > 0:
            calls[words[-1]] += n
    spans = {}
    for target, n_calls in calls.items():
        k = at.get(target)
        if k is None:
            continue
        end = k
        while end < len(instructions) - 1 and "RET" not in instructions[end]["Source"]:
            end += 1
        spans[target] = (k, end, n_calls)
    return spans


def summary(instructions: list[dict], top: int = 8) -> dict:
    executed = [_count(i.get("Instructions Executed", "0")) for i in instructions]
    total = sum(executed)
    by_op = collections.Counter()
    for i, n in zip(instructions, executed):
        by_op[opcode(i["Source"])] += n
    subs = []
    for target, (k, end, n_calls) in subroutine_spans(instructions).items():
        inside = sum(executed[k:end + 1])
        subs.append(dict(address=target, length=end - k + 1, calls=int(n_calls), executed=int(inside),
                         share=inside / total if total else 0.0))
    subs.sort(key=lambda s: -s["executed"])
    return dict(executed=int(total), static=len(instructions),
                top_opcodes={op: int(n) for op, n in by_op.most_common(top)}, subroutines=subs)


def disassembly(path: Path) -> dict[str, list[tuple[str, list[tuple[str, int]]]]]:
    """Per kernel of an `nvdisasm -gi` listing: (opcode, inline stack) per instruction, the stack
    as (file, line) from the innermost frame out."""
    out, name, stack, fresh = {}, None, [], False
    for line in path.read_text().splitlines():
        m = re.match(r"\.text\.(\w+)_[0-9a-f]{8}_cuda_kernel_forward:", line)
        if m:
            name, stack = m.group(1), []
            out[name] = []
            continue
        m = re.match(r'\s*//## File "([^"]+)", line (\d+)', line)
        if m:
            if not fresh:
                stack, fresh = [], True
            stack.append((m.group(1), int(m.group(2))))
            continue
        m = re.match(r"\s*/\*[0-9a-f]{4,}\*/\s+(.*?)\s*;?\s*$", line)
        if m and name is not None:
            fresh = False
            out[name].append((opcode(m.group(1)), list(stack)))
    return out


def enclosing_functions(path: str) -> list[tuple[int, int, str]]:
    """(first line, last line, name) of every def in a Python file (empty if it is not there)."""
    try:
        tree = ast.parse(Path(path).read_text())
    except (OSError, SyntaxError):
        return []
    return [(n.lineno, n.end_lineno, n.name) for n in ast.walk(tree) if isinstance(n, ast.FunctionDef)]


def stall_column(row: dict) -> str | None:
    """The source page's column of warp-state samples (all of them, issued or not), by its name
    ("Warp Stall Sampling (All Samples)" in the ncu versions this was written for; not yet checked
    against a real export, so matched loosely); None if the CSV has none."""
    return next((k for k in row if "Stall Sampling" in k and "All" in k), None)


def function_shares(instructions: list[dict], listing: list[tuple[str, list[tuple[str, int]]]], top: int = 16,
                    column: str = "Instructions Executed") -> dict:
    """A column (default: executed instructions; stall_column's: where the warps were found, so
    where the time went) per innermost project function (file:def), as shares; a called
    subroutine's instructions count for the subroutine (they carry no line of their own)."""
    if [opcode(i["Source"]) for i in instructions] != [op for op, _ in listing]:
        raise SystemExit("the disassembly is not the profiled code (opcodes differ): compile the profiled revision "
                         "with the same Warp (kernel_resources.py --cubin)")
    inside = {}
    for target, (k, end, _) in subroutine_spans(instructions).items():
        inside.update({m: f"(subroutine at {target})" for m in range(k, end + 1)})
    defs, shares = {}, collections.Counter()
    for m, (ins, (_, stack)) in enumerate(zip(instructions, listing)):
        frames = [(f, n) for f, n in stack if f.endswith(".py")]
        key = inside.get(m, "(no project line)")
        if frames and m not in inside:
            f, n = frames[0]
            spans = defs.setdefault(f, enclosing_functions(f))
            inner = max((s for s in spans if s[0] <= n <= s[1]), key=lambda s: s[0], default=None)
            key = f"{Path(f).name}:{inner[2] if inner else n}"
        shares[key] += _count(ins.get(column, "0"))
    total = sum(shares.values()) or 1.0
    return {k: v / total for k, v in shares.most_common(top)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("csv", type=Path)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--lines", type=Path, default=None, help="nvdisasm -gi listing of the profiled code")
    args = ap.parse_args()
    profiled = kernels(args.csv)
    result = {name: summary(ins) for name, ins in profiled.items()}
    if args.lines:
        listing = disassembly(args.lines)
        for name, ins in profiled.items():
            if name in listing:
                result[name]["functions"] = function_shares(ins, listing[name])
                column = stall_column(ins[0]) if ins else None
                if column is None:
                    print(f"{name}: the CSV has no warp-state sample column (profile with --section SourceCounters); "
                          f"its columns: {', '.join(ins[0]) if ins else 'none'}")
                else:
                    result[name]["stall_samples"] = int(sum(_count(i.get(column, "0")) for i in ins))
                    result[name]["functions_by_samples"] = function_shares(ins, listing[name], column=column)
    for name, s in result.items():
        print(f"{name}: {s['executed']:,} warp instructions executed ({s['static']} in the code)")
        print("  most executed: " + ", ".join(f"{op} {n:,}" for op, n in s["top_opcodes"].items()))
        for sub in s["subroutines"]:
            print(f"  subroutine at {sub['address']} ({sub['length']} instructions): {sub['calls']:,} calls, "
                  f"{sub['executed']:,} executed, {100 * sub['share']:.1f} %")
        for fn, share in s.get("functions", {}).items():
            print(f"  {100 * share:5.1f} %  {fn}")
        if "functions_by_samples" in s:
            print(f"  by warp-state samples ({s['stall_samples']:,}), where the time went:")
            for fn, share in s["functions_by_samples"].items():
                print(f"  {100 * share:5.1f} %  {fn}")
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()

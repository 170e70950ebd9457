"""Per-kernel GPU times from CUDA events (Warp's timing API), shared by the benchmarks."""
from __future__ import annotations

import numpy as np
import warp as wp


def kernel_times(fn, reps: int, activities: int = wp.TIMING_KERNEL) -> dict:
    """Median time of each kernel launched by fn() [s per call of fn], over reps calls (CUDA only);
    activities: Warp's timing filter (wp.TIMING_ALL adds copies, fills and Warp's built-in kernels,
    the HashGrid build's among them; not the radix sorts it calls)."""
    wp.timing_begin(cuda_filter=activities)
    for _ in range(reps):
        fn()
    per_call = {}
    for t in wp.timing_end():
        per_call.setdefault(t.name, []).append(1e-3 * t.elapsed)
    # a kernel launched several times per call: sum its launches of one call before the median
    out = {}
    for name, ts in per_call.items():
        k = max(1, len(ts) // reps)
        out[name] = float(np.median(np.add.reduceat(np.asarray(ts), np.arange(0, len(ts), k))))
    return out

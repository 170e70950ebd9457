#!/usr/bin/env bash
# Nsight Compute over one direct step of the settled pile's five per-step kernels (the screen, the
# planes pass, both force kernels, the integration), on the GPU machine (ncu is there, Warp must be
# installed: ../shared/GPU.md). Writes OUT/prof.ncu-rep, OUT/sass.csv (the SASS page: executed
# instructions and warp-state samples per instruction) and OUT/details.csv (stall reasons, occupancy,
# scheduler statistics per kernel).
#
#   bash benchmarks/ncu_step.sh OUT [BODIES]          # on the GPU machine, from the repo's root
#
# Then, here: the same code compiled with line information, and where the samples fall by function:
#   python benchmarks/kernel_resources.py --modules contact contact_candidates integration --cubin cub
#   for f in cub/*/*.cubin; do nvdisasm -gi -c "$f"; done > cub/all.sass   # nvdisasm: CUDA toolkit or
#                                                     # the nvidia-cuda-nvdisasm wheel
#   python benchmarks/sass_summary.py OUT/sass.csv --lines cub/all.sass --json sass.json
# (launch-skip: past the first 20 of 30 steps; each step launches each of the five kernels once.)
set -euo pipefail
OUT=$(realpath -m "$1")  # before the cd below
BODIES=${2:-1e4}
NCU=$(command -v ncu || ls /usr/local/cuda*/bin/ncu /opt/nvidia/nsight-compute/*/ncu 2>/dev/null | head -1)
cd "$(dirname "$0")"
"$NCU" --clock-control none \
  -k regex:'planes_edge_pairs|edge_contact_forces|vertex_contact_forces|screen_vertex_entries|integrate_bodies' \
  --launch-skip 100 --launch-count 5 --section SourceCounters --section WarpStateStats --section LaunchStats \
  --section Occupancy --section SchedulerStats -o "$OUT/prof" -f \
  python3 profile_steps.py --bodies "$BODIES" --steps 30 --lineinfo
"$NCU" -i "$OUT/prof.ncu-rep" --page source --csv --print-source sass > "$OUT/sass.csv"
"$NCU" -i "$OUT/prof.ncu-rep" --page details --csv > "$OUT/details.csv"

#!/usr/bin/env bash
# Kernel benchmark, ours and PyTorch's, same machine, same run, 2 threads.
# Usage: tools/bench/kernels.sh [VENV]   (VENV from ../shared/torch-reference/setup.sh)
set -euo pipefail
cd "$(dirname "$0")/../.."
VENV=${1:-$HOME/.venvs/viper-torch}
T=${THREADS:-2}
tmp=$(mktemp -d)
gcc -O2 -mavx512f -fopenmp ../shared/torch-reference/fma_peak.c -o "$tmp/fma_peak"
OMP_NUM_THREADS=$T "$tmp/fma_peak" | tee "$tmp/peak.txt"
# the median of the all-thread peaks
peak=$(grep -o '[0-9.]* GFLOP/s *$' "$tmp/peak.txt" | awk '{print $1}' | sort -n | awk '{a[NR]=$1} END {print a[int((NR+1)/2)]}')
echo "fp32 FMA peak, $T threads: $peak GFLOP/s"
# BENCH_COMPARE_FAER: each figure also with faer's products in place of our packed kernel
BENCH_COMPARE_FAER=1 RAYON_NUM_THREADS=$T FMA_PEAK_GFLOPS=$peak cargo bench -p tensor --bench kernels
"$VENV/bin/python" tools/bench/torch_kernels.py "$T"

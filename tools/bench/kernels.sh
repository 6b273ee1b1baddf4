#!/usr/bin/env bash
# Kernel benchmark, ours and PyTorch's, same machine, same run, 2 threads.
# Usage: tools/bench/kernels.sh [VENV]   (VENV from ../shared/torch-reference/setup.sh)
set -euo pipefail
cd "$(dirname "$0")/../.."
VENV=${1:-$HOME/.venvs/viper-torch}
T=${THREADS:-2}
tmp=$(mktemp -d)
# the FMA peak on the widest vectors this CPU has (AVX-512 or AVX2)
RAYON_NUM_THREADS=$T cargo run -q --release -p tensor --example fma_peak | tee "$tmp/peak.txt"
peak=$(sed -n 's/^median, .* threads: \([0-9.]*\) GFLOP\/s$/\1/p' "$tmp/peak.txt")
# BENCH_COMPARE_FAER: each figure also with faer's products in place of our packed kernel
BENCH_COMPARE_FAER=1 RAYON_NUM_THREADS=$T FMA_PEAK_GFLOPS=$peak cargo bench -p tensor --bench kernels
"$VENV/bin/python" tools/bench/torch_kernels.py "$T"

#!/usr/bin/env bash
# The whole network, ours then PyTorch's, same machine, back to back, 2 threads:
# inference at 448x448 batch 1 and one 2+2 training step; then the
# quickstart's step (4+4 at 64x64).
# Usage: tools/bench/network.sh [VENV]   (VENV from ../shared/torch-reference/setup.sh)
set -euo pipefail
cd "$(dirname "$0")/../.."
VENV=${1:-$HOME/.venvs/viper-torch}
export RAYON_NUM_THREADS=${THREADS:-2}
# the host's phase: FMA peak, memory read rate, thread handoff
cargo run -q --release -p tensor --example fma_peak
cargo bench -p nn --bench network -- infer --reps 5
cargo bench -p nn --bench network -- train --reps 2
"$VENV/bin/python" ../shared/torch-reference/torch_bench.py --sections env,peak,infer,train --threads "$RAYON_NUM_THREADS"
cargo bench -p nn --bench network -- train --size 64 --full 4 --weak 4 --reps 7
"$VENV/bin/python" ../shared/torch-reference/torch_bench.py --sections train --size 64 --train-batches 4x4 --threads "$RAYON_NUM_THREADS"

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
# where the vCPUs sit, between the sections (round trip ~60 ns: one core
# complex; ~350 ns: two, where the 64x64 step is slower on both sides)
placement() { cargo run -q --release -p tensor --example fma_peak -- placement; }
cargo bench -p nn --bench network -- infer --reps 5
placement
cargo bench -p nn --bench network -- train --reps 2
placement
"$VENV/bin/python" ../shared/torch-reference/torch_bench.py --sections env,peak,infer,train --threads "$RAYON_NUM_THREADS"
placement
cargo bench -p nn --bench network -- train --size 64 --full 4 --weak 4 --reps 7
placement
"$VENV/bin/python" ../shared/torch-reference/torch_bench.py --sections train --size 64 --train-batches 4x4 --threads "$RAYON_NUM_THREADS"
placement

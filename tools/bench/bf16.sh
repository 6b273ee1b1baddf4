#!/usr/bin/env bash
# bf16 against float32, ours then PyTorch's (its bf16 under torch.autocast),
# same machine, back to back, 2 threads: inference at 448x448 batch 1, one
# 2+2 training step at 448x448, the quickstart's 4+4 step at 64x64; then
# the bf16 unit's peak (fma_peak) and each bf16 convolution pass's share
# of it (inference and the 2+2 step).
# Usage: tools/bench/bf16.sh [VENV]   (VENV from ../shared/torch-reference/setup.sh)
set -euo pipefail
cd "$(dirname "$0")/../.."
VENV=${1:-$HOME/.venvs/viper-torch}
export RAYON_NUM_THREADS=${THREADS:-2}
grep -o -m1 -w 'amx_bf16\|avx512_bf16' /proc/cpuinfo | sort -u || echo "no AMX, no AVX-512-BF16"
for p in "" --bf16; do
  cargo bench -p nn --bench network -- infer --reps 5 $p
  cargo bench -p nn --bench network -- train --reps 2 $p
  cargo bench -p nn --bench network -- train --size 64 --full 4 --weak 4 --reps 7 $p
done
# the bf16 peak of the unit the products run on (AMX's where the CPU has
# it, else AVX-512-BF16's), and every bf16 convolution pass's share of it
PEAKS=$(cargo run -q --release -p tensor --example fma_peak)
echo "$PEAKS"
PEAK=$(echo "$PEAKS" | sed -n 's/^median bf16 AMX, [0-9]* threads: \([0-9.]*\).*/\1/p')
[ -n "$PEAK" ] || PEAK=$(echo "$PEAKS" | sed -n 's/^median bf16, [0-9]* threads: \([0-9.]*\).*/\1/p')
if [ -n "$PEAK" ]; then
  cargo bench -p nn --bench network -- infer --reps 3 --bf16 --conv-trace --peak "$PEAK"
  cargo bench -p nn --bench network -- train --reps 1 --bf16 --conv-trace --peak "$PEAK"
fi
T="$VENV/bin/python ../shared/torch-reference/torch_bench.py --threads $RAYON_NUM_THREADS"
$T --sections env,infer
for p in fp32 bf16; do
  $T --sections train --train-batches 2x2 --train-precision $p
  $T --sections train --size 64 --train-batches 4x4 --train-precision $p
done

#!/usr/bin/env bash
# bf16 against float32, ours then PyTorch's (its bf16 under torch.autocast),
# same machine, back to back, 2 threads: inference at 448x448 batch 1, one
# 2+2 training step at 448x448, the quickstart's 4+4 step at 64x64.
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
T="$VENV/bin/python ../shared/torch-reference/torch_bench.py --threads $RAYON_NUM_THREADS"
$T --sections env,infer
for p in fp32 bf16; do
  $T --sections train --train-batches 2x2 --train-precision $p
  $T --sections train --size 64 --train-batches 4x4 --train-precision $p
done

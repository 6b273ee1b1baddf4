#!/usr/bin/env bash
# Data-parallel training on this machine (Open MPI, 2 ranks, 1 thread each):
# the all-reduce of ViPER's 38.6 M gradients between two local ranks, then the
# 448² training step of 1 rank against 2 ranks with 2 fully + 2 weakly
# labelled images per rank and step (so 2 ranks do twice the samples), and
# for comparison one process with 2 threads (the 2 + 2 step).
# Usage: tools/bench/ranks.sh   (needs libopenmpi-dev openmpi-bin)
set -euo pipefail
cd "$(dirname "$0")/../.."
export RAYON_NUM_THREADS=1 OMPI_ALLOW_RUN_AS_ROOT=1 OMPI_ALLOW_RUN_AS_ROOT_CONFIRM=1
STEPS=${STEPS:-4}
cargo build --release -p viper --features mpi --bin viper --example allreduce
mpirun --oversubscribe -np 2 -x RAYON_NUM_THREADS target/release/examples/allreduce 10
out=target/bench-ranks
rm -rf "$out" && mkdir -p "$out"
target/release/viper synth --out "$out/data" --frames 8 --recordings 2,2,1,1 --seed 1 >/dev/null
run() { # name ranks [threads]
    local batch=$((2 * $2))
    cat >"$out/$1.toml" <<CFG
data_root = "$out/data"
train_folder = ["train/solid"]
image_size = 448
batch_size = $batch
num_epochs = 1
train_iters_per_epoch = $((batch * STEPS))
validate = false
keep_checkpoints = 1
CFG
    local cmd=(target/release/viper train --config "$out/$1.toml" --out "$out/$1" --quiet)
    if [ "$2" -gt 1 ]; then cmd=(mpirun --oversubscribe -np "$2" -x RAYON_NUM_THREADS "${cmd[@]}"); fi
    RAYON_NUM_THREADS=${3:-1} /usr/bin/time -f "$1: peak RSS per rank %M KB" "${cmd[@]}"
    # step time from the log (samples / samples_per_s), the first step left out
    awk -F, -v n="$1" 'NR > 2 { t = 2 * '"$batch"' / $12; s += t; k++ }
        END { printf "%s: %d steps, mean %.2f s per step, %.2f images/s\n", n, k, s / k, 2 * '"$batch"' * k / s }' \
        "$out/$1/train_log.csv"
}
lscpu | grep -E "Model name|^CPU\(s\)"
run one-rank 1
run two-ranks 2
run one-rank-two-threads 1 2

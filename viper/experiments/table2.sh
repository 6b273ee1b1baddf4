#!/usr/bin/env bash
# The paper's Table II in simulation: the four loss variants (neither,
# + domain, + F/T, both) trained on the synthetic lab (full labels) + wild
# (F/T labels only) data, evaluated on the wild-domain test set.
#
#   viper/experiments/table2.sh [OUT_DIR]        (env: SIZE EPOCHS SAMPLES BATCH LR SEEDS)
#
# Short from-scratch runs, so the quickstart's settings: Adam 3e-4, no decoder
# dropout, no colour jitter (the reference: 1e-3, 0.2, jitter, 30 epochs from
# an ImageNet encoder).
#
# Writes OUT_DIR/table2.md; EXPERIMENTS.md holds the figures of the last run.
set -euo pipefail
OUT=${1:-experiments-out}
SIZE=${SIZE:-64}
EPOCHS=${EPOCHS:-10}
SAMPLES=${SAMPLES:-128}
BATCH=${BATCH:-4}
LR=${LR:-3e-4}
SEEDS=${SEEDS:-0}
ROOT=$(cd "$(dirname "$0")/../.." && pwd)
cargo build --release -q -p viper --manifest-path "$ROOT/Cargo.toml"
VIPER="$ROOT/target/release/viper"
mkdir -p "$OUT"
DATA="$OUT/data"
[ -f "$DATA/calibration_data.npz" ] || "$VIPER" synth --out "$DATA" --width $((SIZE * 2)) --height $((SIZE * 3 / 2)) \
    --frames 40 --recordings 10,10,2,6 --seed 100
{
  echo "| variant | seed | wild vol IoU % (kPa) | wild vol IoU % (released evaluator) | wild contact acc % | weak contact acc % | RMSE F (N) | RMSE T (N·m) | lab vol IoU % | lab contact acc % |"
  echo "|---|---|---|---|---|---|---|---|---|---|"
} > "$OUT/table2.md"
for seed in $SEEDS; do
  for v in neither domain-only ft-only both; do
    RUN="$OUT/$v-$seed"
    cat > "$OUT/$v-$seed.toml" <<TOML
data_root = "$DATA"
train_folder = ["train/solid"]
image_size = $SIZE
batch_size = $BATCH
num_epochs = $EPOCHS
train_iters_per_epoch = $SAMPLES
lr_milestones = [$((EPOCHS - 1))]
validate = false
seed = $seed
learning_rate_initial = $LR
decoder_dropout = 0.0
transform = []
TOML
    RESUME=""
    [ -d "$RUN/checkpoints" ] && RESUME="--resume"
    "$VIPER" train --config "$OUT/$v-$seed.toml" --out "$RUN" --ablation "$v" $RESUME --quiet
    "$VIPER" eval --weights "$RUN/model.safetensors" --data "$DATA" --out "$RUN/eval" --examples 2 --quiet
    # pull the wild-test rows out of the report (its tables: metric | kPa vs kPa | released evaluator | ...)
    awk -v v="$v" -v s="$seed" '
      /^## weak_test/ {w=1; l=0} /^## test/ {w=0; l=1}
      w && /^\| volumetric IoU, % \|/ {split($0,a,"|"); iou=a[3]; piou=a[4]}
      w && /^\| contact accuracy/ {split($0,a,"|"); acc=a[3]}
      w && /weak contact accuracy/ {split($0,a,"|"); wacc=a[3]}
      w && /RMSE force/ {split($0,a,"|"); rf=a[3]}
      w && /RMSE torque/ {split($0,a,"|"); rt=a[3]}
      l && /^\| volumetric IoU, % \|/ {split($0,a,"|"); liou=a[3]}
      l && /^\| contact accuracy/ {split($0,a,"|"); lacc=a[3]}
      END {printf "| %s | %s |%s|%s|%s|%s|%s|%s|%s|%s|\n", v, s, iou, piou, acc, wacc, rf, rt, liou, lacc}
    ' "$RUN/eval/report.md" >> "$OUT/table2.md"
  done
done
cat "$OUT/table2.md"

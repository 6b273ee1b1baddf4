#!/usr/bin/env bash
# Builds the robot binaries (viper, tools) fully static for x86_64 Linux
# (glibc static-pie; default features only, so no C++ or system libraries),
# then checks they have no dynamic loader and run with an empty environment.
# Output: target/x86_64-unknown-linux-gnu/release/{viper,tools}; copy either to the robot.
set -euo pipefail
cd "$(dirname "$0")/.."
RUSTFLAGS="-C target-feature=+crt-static" cargo build --release --target x86_64-unknown-linux-gnu -p viper -p tools
for b in viper tools; do
  bin=target/x86_64-unknown-linux-gnu/release/$b
  if readelf -l "$bin" | grep -q INTERP; then
    echo "$bin is dynamically linked" >&2
    exit 1
  fi
  env -i "$bin" --version
done
echo "static binaries ok"

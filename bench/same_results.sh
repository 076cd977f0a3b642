#!/usr/bin/env bash
# The evaluations a behaviour-free change must leave byte-identical: run it with the binary
# before the change and with the one after, then `diff -r` the two output folders.
#
#   bash bench/same_results.sh OLD_BIN /tmp/before SNAPSHOTS   # makes SNAPSHOTS with OLD_BIN
#   bash bench/same_results.sh NEW_BIN /tmp/after SNAPSHOTS    # reuses them
#   diff -r /tmp/before /tmp/after && echo same
#
# SNAPSHOTS (made once, by the first binary given) holds a 4-iteration MLP snapshot of
# configs/test/tiny.toml and a 2-iteration PS-Net snapshot of configs/test/psnet_tiny.toml.
# The outputs: `gallop eval` on flat ground, on the terrain preset with sampled actions, and
# on PS-Net; `eval --table` (text and JSON) on both. Wall-clock lines are dropped.
set -euo pipefail
bin=$1 out=$2 snaps=$3
cd "$(dirname "$0")/.."
mkdir -p "$out"
mlp="$snaps/mlp/snapshots/latest.onnx" psnet="$snaps/psnet/snapshots/latest.onnx"
[ -f "$mlp" ] || "$bin" train --config configs/test/tiny.toml --iterations 4 --run-dir "$snaps/mlp" >/dev/null 2>&1
[ -f "$psnet" ] || "$bin" train --config configs/test/psnet_tiny.toml --iterations 2 --run-dir "$snaps/psnet" >/dev/null 2>&1
"$bin" eval --policy "$mlp" --envs 16 --seconds 10 --seed 7 > "$out/flat.txt" 2>/dev/null
"$bin" eval --policy "$mlp" --config configs/train/terrain.toml --envs 16 --seconds 5 --seed 3 \
  --stochastic > "$out/terrain.txt" 2>/dev/null
"$bin" eval --table --policy "$mlp" --robots 10 --config configs/test/tiny.toml \
  --json "$out/table_mlp.json" > "$out/table_mlp.txt" 2>/dev/null
"$bin" eval --table --policy "$psnet" --robots 10 --config configs/test/psnet_tiny.toml \
  --skill "High Jump" --skill Crawl --json "$out/table_psnet.json" > "$out/table_psnet.txt" 2>/dev/null
"$bin" eval --policy "$psnet" --config configs/test/psnet_tiny.toml --envs 8 --seconds 4 --seed 5 \
  > "$out/psnet.txt" 2>/dev/null
sed -i -E '/^\([0-9]+ s\)$/d' "$out"/*.txt
ls "$out"

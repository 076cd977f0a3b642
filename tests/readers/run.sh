#!/usr/bin/env bash
# Checks of Gallop's outputs with the third-party readers users open them with, run by
# .ci/run after the cargo tests: TensorBoard's EventAccumulator on a run folder's event
# files (written across a resume after a simulated crash). Installs its readers into
# target/readers-venv.
#
#   tests/readers/run.sh [path/to/gallop]
set -euo pipefail
root="$(cd "$(dirname "$0")/../.." && pwd)"
bin="${1:-$root/target/release/gallop}"
venv="$root/target/readers-venv"
if ! "$venv/bin/python" -c 'import tensorboard' 2>/dev/null; then
  python3 -m venv "$venv"
  "$venv/bin/pip" install -q tensorboard==2.20.0
fi
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
printf 'extends = "%s/configs/test/tiny.toml"\n[learner]\ncheckpoint_every = 4\n' "$root" > "$work/tb.toml"
run="$work/run"
"$bin" train --config "$work/tb.toml" --iterations 6 --run-dir "$run" 2>/dev/null
# A crash after iteration 6 whose last checkpoint was iteration 4: the resumed run redoes 5
# and 6, and TensorBoard must show them once.
cp "$run/checkpoints/ckpt_000004.bin" "$run/checkpoints/latest.bin"
"$bin" train --resume "$run" --iterations 9 2>/dev/null
[ "$(ls "$run/tb" | wc -l)" = 2 ] || { echo "expected two event files in $run/tb"; exit 1; }
"$venv/bin/python" "$root/tests/readers/tensorboard_check.py" "$run"

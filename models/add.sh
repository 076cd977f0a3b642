#!/usr/bin/env bash
# Commits a trained snapshot as models/NAME.onnx with its card (models/NAME.toml) and the
# config it was trained with (models/NAME.config.toml):
#
#   [COMMIT=abc1234] bash models/add.sh RUN_DIR NAME "THE COMMAND THAT TRAINED IT" [SNAPSHOT]
#
# COMMIT is the commit whose binary trained it (default: HEAD).
# SNAPSHOT defaults to RUN_DIR/snapshots/latest.onnx. The card holds the sha256, the command,
# the iteration, the samples and wall time summed from RUN_DIR/metrics.jsonl (every iteration
# once, resumes included), the commit and the date. `cargo test` checks every card
# (tests/runs/models.rs).
set -euo pipefail
run=${1:?run dir}; name=${2:?name}; command=${3:?command}
snap=${4:-$run/snapshots/latest.onnx}
here=$(cd "$(dirname "$0")" && pwd)
cp "$snap" "$here/$name.onnx"
cp "$run/config.toml" "$here/$name.config.toml"
python3 - "$run" "$name" "$command" "$here" <<'PY'
import hashlib, json, subprocess, sys, datetime
run, name, command, here = sys.argv[1:]
onnx = open(f"{here}/{name}.onnx", "rb").read()
m = [json.loads(l) for l in open(f"{run}/metrics.jsonl")]
samples = sum(x["batch_steps"] for x in m)
wall = sum(x["batch_steps"] / x["steps_per_s"] for x in m if x["steps_per_s"] > 0)
import os
commit = os.environ.get("COMMIT") or subprocess.run(
    ["git", "-C", here, "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
q = lambda s: json.dumps(s)  # a TOML basic string is a JSON string
card = f"""# The card of models/{name}.onnx (written by models/add.sh).
onnx = {q(name + ".onnx")}
sha256 = {q(hashlib.sha256(onnx).hexdigest())}
config = {q(name + ".config.toml")}
command = {q(command)}
iteration = {m[-1]["iteration"]}
samples = {samples}
wall_s = {round(wall)}
commit = {q(commit)}
date = {q(datetime.date.today().isoformat())}
"""
open(f"{here}/{name}.toml", "w").write(card)
print(card)
PY

#!/usr/bin/env bash
# Checks of Gallop's outputs with the third-party readers users open them with, run by
# .ci/run after the cargo tests:
# - TensorBoard's EventAccumulator on a run folder's event files (written across a resume
#   after a simulated crash);
# - a real Prometheus (Debian's package, installed here if missing) scraping `gallop train
#   --metrics-listen` every second, asked for each family through its HTTP API;
# - Python's `mcap` + `mcap-protobuf-support` on an MCAP episode that `tests/runs/record.rs`
#   writes next to the joint series it read from the simulation.
# Installs the Python readers into target/readers-venv.
#
#   tests/readers/run.sh [path/to/gallop]
set -euo pipefail
root="$(cd "$(dirname "$0")/../.." && pwd)"
bin="${1:-$root/target/release/gallop}"
venv="$root/target/readers-venv"
if ! "$venv/bin/python" -c 'import tensorboard, mcap_protobuf' 2>/dev/null; then
  python3 -m venv "$venv"
  "$venv/bin/pip" install -q tensorboard==2.20.0 mcap==1.6.0 mcap-protobuf-support==0.6.0
fi
work="$(mktemp -d)"
pids=()
trap 'kill "${pids[@]}" 2>/dev/null; wait 2>/dev/null; rm -rf "$work"' EXIT
# --- MCAP (Foxglove) ---
# The cargo tests built this test already (same profile): this only runs it again, keeping
# its files.
GALLOP_RECORD_FIXTURE="$work/mcap" cargo test --release --quiet --manifest-path "$root/Cargo.toml" --test runs -- --exact record::episode_decodes_and_matches_the_simulation >/dev/null
"$venv/bin/python" "$root/tests/readers/mcap_check.py" "$work/mcap"

free_port() { python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'; }
printf 'extends = "%s/configs/test/tiny.toml"\n[learner]\ncheckpoint_every = 4\n' "$root" > "$work/tb.toml"
run="$work/run"
"$bin" train --config "$work/tb.toml" --iterations 6 --run-dir "$run" 2>/dev/null
# A crash after iteration 6 whose last checkpoint was iteration 4: the resumed run redoes 5
# and 6, and TensorBoard must show them once.
cp "$run/checkpoints/ckpt_000004.bin" "$run/checkpoints/latest.bin"
"$bin" train --resume "$run" --iterations 9 2>/dev/null
[ "$(ls "$run/tb" | wc -l)" = 2 ] || { echo "expected two event files in $run/tb"; exit 1; }
"$venv/bin/python" "$root/tests/readers/tensorboard_check.py" "$run"

# --- Prometheus ---
if ! command -v prometheus >/dev/null; then
  echo "installing Debian's prometheus"
  export DEBIAN_FRONTEND=noninteractive
  apt-get install -y -q --no-install-recommends prometheus >/dev/null 2>&1 || { apt-get update -q >/dev/null && apt-get install -y -q --no-install-recommends prometheus >/dev/null; }
fi
mport=$(free_port); pport=$(free_port)
"$bin" train --config "$root/configs/test/tiny.toml" --iterations 100000 --run-dir "$work/prom-run" --metrics-listen "127.0.0.1:$mport" >"$work/train.log" 2>&1 &
pids+=($!)
cat > "$work/prometheus.yml" <<YML
global:
  scrape_interval: 1s
  evaluation_interval: 1s
scrape_configs:
  - job_name: gallop
    static_configs:
      - targets: ["127.0.0.1:$mport"]
YML
prometheus --config.file="$work/prometheus.yml" --storage.tsdb.path="$work/tsdb" --web.listen-address="127.0.0.1:$pport" >"$work/prometheus.log" 2>&1 &
pids+=($!)
python3 "$root/tests/readers/prometheus_check.py" "http://127.0.0.1:$pport" || { tail -5 "$work/prometheus.log" "$work/train.log"; exit 1; }

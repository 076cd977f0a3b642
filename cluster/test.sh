#!/usr/bin/env bash
# The cluster test, run by .ci/run after the cargo tests:
#   0. the Kubernetes manifests validate strictly against the bundled schemas;
#   then, on the image cluster/image.sh builds and compose.yaml with a tiny config:
#   1. up (broker, learner, 3 actors, sim-robot, deploy): training progresses; a generic
#      gRPC client (Python grpcio-reflection, v1alpha) discovers and calls the broker;
#      the learner's promotion gate promotes a snapshot on its own (recorded as by learner);
#   2. an actor is killed (docker kill, then started) and another crashes (its process
#      killed from the host; the restart policy brings it back): training goes on, both
#      rejoin with new ids;
#   3. the learner's network is cut for ~10 s: it resumes pulling, no iteration lost or
#      repeated, no restart;
#   4. the broker is SIGKILLed and started again: registry intact (a tag, every sha256),
#      actors and learner reconnect by themselves;
#   5. the learner is SIGKILLed and started again: it resumes from its checkpoint and
#      publishes again;
#   6. the deploy agent drove the sim-robot with its policy through all of it and picked up
#      snapshots published after the broker came back;
#   7. docker-compose stop: every process stops gracefully on SIGTERM (exit code 0) and
#      the learner's last checkpoint is its last iteration.
# Each step prints what it measured. Containers, networks and volumes are removed whatever
# happens. Needs Docker with docker-compose (1.29 or v2) and python3 (nothing else: no curl).
#
#   cluster/test.sh [path/to/gallop]      (default target/release/gallop, built if absent)
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
t_start=$(date +%s)
exec 3>&1  # the script's own stdout, for the cleanup (a failing step may have redirected it)
bin="${1:-$root/target/release/gallop}"

say() { printf '[cluster %4ss %s] %s\n' "$(( $(date +%s) - t_start ))" "$(date -u +%T)" "$*"; }
fail() { say "FAIL: $*" >&2; exit 1; }

# --- 0. Python tools and the Kubernetes manifests --------------------------------------
venv="$root/target/cluster-venv"
if [ ! -x "$venv/bin/kubernetes-validate" ] || ! "$venv/bin/python" -c 'import grpc_reflection, grpc_health' 2>/dev/null; then
  say "installing kubernetes-validate and grpcio-reflection into $venv"
  python3 -m venv "$venv"
  "$venv/bin/pip" install -q kubernetes-validate==1.37.0 grpcio==1.86.0 grpcio-reflection==1.85.1 grpcio-health-checking==1.86.0
fi
manifests=$(ls cluster/k8s/*.yaml | grep -v kustomization.yaml)
"$venv/bin/kubernetes-validate" --strict --quiet $manifests || fail "Kubernetes manifests do not validate"
# Secure like compose: every client dials https with secure.toml, every pod that reads it
# mounts the credentials Secret, and no pod mounts a secret its role does not read.
"$venv/bin/python" - $manifests <<'PY' || fail "Kubernetes manifests are not secure by default"
import sys, yaml
needs = {"broker": {"actor.token", "learner.token", "deploy.token", "admin.token", "broker.pem", "broker.key", "ca.pem"},
         "learner": {"learner.token", "ca.pem", "signing.key", "signing.pub"},
         "actor": {"actor.token", "ca.pem", "signing.pub"},
         "deploy": {"deploy.token", "ca.pem", "signing.pub"}}
seen = set()
for path in sys.argv[1:]:
    for doc in yaml.safe_load_all(open(path)):
        if not doc or doc.get("kind") not in ("Deployment", "StatefulSet"):
            continue
        pod = doc["spec"]["template"]["spec"]
        for c in pod["containers"]:
            args, role = c["args"], c["args"][0]
            assert "/etc/gallop/secure.toml" in args, f"{path}: {role} runs without secure.toml"
            if "--broker" in args:
                assert args[args.index("--broker") + 1].startswith("https://"), f"{path}: {role} dials plaintext"
            keys = {i["key"] for v in pod["volumes"] if "secret" in v for i in v["secret"]["items"]}
            assert keys == needs[role], f"{path}: {role} mounts {sorted(keys)}, needs {sorted(needs[role])}"
            seen.add(role)
assert seen == set(needs), seen
PY
say "0. Kubernetes manifests valid (strict): $(echo $manifests | wc -w) files; TLS, tokens and signing keys per role"

# --- the cluster ------------------------------------------------------------------------
if command -v docker-compose >/dev/null; then compose_bin=(docker-compose); else compose_bin=(docker compose); fi
[ -x "$bin" ] || cargo build --release
cluster/image.sh "$bin"
proj="gallop-test-$$"
port=$(python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
# The deploy agent follows a tag of the test's own: the test points it at version 1, the
# learner's initial policy (its seed is fixed, and it stands the sim-robot up), so what the
# robot does does not hang on how far a tiny training run got.
# Secure by default: test credentials (gallop certs, gallop keygen) mounted at /secrets and
# readable by the containers' uid; the host's own calls use the same files through a config
# naming their host paths.
secrets=$(mktemp -d "/tmp/$proj.secrets.XXXX")
"$bin" certs --out "$secrets" >/dev/null && "$bin" keygen --out "$secrets" >/dev/null || fail "gallop certs / keygen"
chmod -R a+rX "$secrets"
# host_config DIR: DIR/host.toml, the host's config for a cluster whose admin token and CA
# are DIR/tokens/admin.token and DIR/ca.pem.
host_config() {
  printf '[security.tokens]\nadmin = { file = "%s/tokens/admin.token" }\n[security.tls]\nca = "%s/ca.pem"\n' \
    "$1" "$1" > "$1/host.toml"
}
host_config "$secrets"
sec=(--config "$secrets/host.toml")
export GALLOP_CONFIG=cluster/test.toml GALLOP_BROKER_PORT=$port GALLOP_LOG=info GALLOP_IMAGE=gallop:local GALLOP_DEPLOY_TAG=robot-test GALLOP_SECRETS=$secrets
url="https://127.0.0.1:$port"
dc() { "${compose_bin[@]}" -p "$proj" -f "$root/compose.yaml" "$@"; }
# The GPU learner's overlay resolves over compose.yaml: the learner alone takes the gpu image,
# one NVIDIA GPU with the graphics capability (Vulkan) and configs/cluster/gpu.toml.
"${compose_bin[@]}" -p "$proj" -f "$root/compose.yaml" -f "$root/cluster/compose.gpu.yaml" config 2>/dev/null | "$venv/bin/python" -c '
import sys, yaml
s = yaml.safe_load(sys.stdin)["services"]
l = s["learner"]
assert l["image"] == "gallop:gpu", l["image"]
dev = l["deploy"]["resources"]["reservations"]["devices"][0]
assert dev["driver"] == "nvidia" and {"gpu", "graphics", "compute"} <= set(dev["capabilities"]), dev
assert "graphics" in l["environment"]["NVIDIA_DRIVER_CAPABILITIES"]
assert "/configs/cluster/gpu.toml" in l["command"] and "/configs/cluster/secure.toml" in l["command"], l["command"]
assert all(s[k]["image"] != "gallop:gpu" and "deploy" not in s[k] for k in s if k != "learner")
' || fail "cluster/compose.gpu.yaml does not resolve to a GPU learner over compose.yaml"
say "0. compose.gpu.yaml: the learner on gallop:gpu with an NVIDIA GPU (graphics + compute), the rest unchanged"
cleanup() {
  rc=$?
  exec 1>&3 2>&3
  if [ $rc -ne 0 ]; then
    say "logs (last lines of each service):"
    dc logs --no-color --tail 25 2>&1 | sed 's/^/    /' || true
  fi
  dc down -v --remove-orphans -t 5 >/dev/null 2>&1 || true
  env -u GALLOP_SECRETS "${compose_bin[@]}" -p "${proj}fresh" -f "$root/compose.yaml" down -v --remove-orphans -t 5 >/dev/null 2>&1 || true
  rm -rf "$secrets"
  say "cleaned up (project $proj); exit $rc"
}
trap cleanup EXIT

cid() { dc ps -q "$1" | sed -n "${2:-1}p"; }
# Iterations in the learner's metrics.jsonl, one per line (read from its container's
# volume with docker cp, which also works while the container is stopped).
iterations() { docker cp "$(cid learner)":/data/run/metrics.jsonl - 2>/dev/null | tar -xO 2>/dev/null | python3 -c '
import json, sys
for line in sys.stdin:
    line = line.strip()
    if line:
        print(json.loads(line)["iteration"])' || true; }
last_iteration() { iterations | tail -1; }
count_iterations() { iterations | wc -l; }
# One of the broker's counters (`gallop stats`), and whether it is above $2.
broker_stat() { "$bin" stats --broker "$url" "${sec[@]}" 2>/dev/null | python3 -c "import json, sys; print(json.load(sys.stdin).get('$1', 0))"; }
stat_above() { [ "$(broker_stat "$1")" -gt "$2" ]; }
# Waits until "$@" succeeds, at most $timeout seconds; prints the seconds it took.
wait_for() {
  local timeout=$1 what=$2; shift 2
  local t0=$(date +%s)
  until "$@" >/dev/null 2>&1; do
    [ $(( $(date +%s) - t0 )) -lt "$timeout" ] || fail "timed out after ${timeout}s waiting for: $what"
    sleep 1
  done
  echo $(( $(date +%s) - t0 ))
}
iterations_past() { local n; n=$(last_iteration); [ -n "$n" ] && [ "$n" -gt "$1" ]; }
# Every iteration exactly once, consecutive (no gap, no repeat).
check_consecutive() {
  iterations | python3 -c '
import sys
its = [int(x) for x in sys.stdin.read().split()]
bad = [(a, b) for a, b in zip(its, its[1:]) if b != a + 1]
if not its or bad:
    sys.exit(f"iterations not consecutive: {bad[:5]} (of {len(its)})")
print(f"{len(its)} iterations, {its[0]}..{its[-1]}, each once")'
}
actor_ids() { docker logs "$1" 2>&1 | grep -o 'actor-[0-9a-f]*-[0-9a-f]*-[0-9]*: started' | cut -d: -f1; }
restarts() { docker inspect -f '{{.RestartCount}}' "$1"; }
# Points tag $1 at the newest version; prints "version sha256". Retried: retention (8
# versions here, the learner publishes ~10 a second) may drop it between asking and tagging.
tag_newest() {
  local out
  for _ in 1 2 3 4 5 6 7 8; do
    out=$("$bin" tag --broker "$url" "${sec[@]}" --tag "$1" --version "$(broker_stat latest_version)" 2>/dev/null | python3 -c 'import json,sys; d=json.load(sys.stdin); print(d["version"], d["sha256"])') && { echo "$out"; return 0; }
  done
  return 1
}
# Whether a container's log has a line matching $2 (the whole log is read first: with
# pipefail, `docker logs | grep -q` can fail on the SIGPIPE grep's early exit causes).
logs_have() { docker logs "$1" > "/tmp/$proj.grep.log" 2>&1; grep -q -- "$2" "/tmp/$proj.grep.log"; }

# --- 1. up --------------------------------------------------------------------------------
# Everything but the actors first: the learner publishes its initial policy (version 1) and
# waits for data, so the robot's tag names it before retention could drop it.
dc up -d broker learner sim-robot deploy >/dev/null 2>&1 || { dc up -d broker learner sim-robot deploy; fail "docker-compose up"; }
s=$(wait_for 120 "the broker to be healthy" "$bin" health "$url" "${sec[@]}")
say "1. broker healthy after ${s}s (gallop health over the published port)"
wait_for 60 "the learner's first snapshot" "$bin" tag --broker "$url" "${sec[@]}" --tag robot-test --version 1 >/dev/null
dc up -d --scale actor=3 >/dev/null 2>&1 || { dc up -d --scale actor=3; fail "docker-compose up --scale actor=3"; }
s=$(wait_for 240 "3 training iterations" iterations_past 2)
say "1. training: iteration $(last_iteration) ${s}s after the broker was healthy; $(broker_stat ingest_streams) actor streams"
"$venv/bin/python" cluster/reflection_check.py "127.0.0.1:$port" "$secrets/ca.pem" "$secrets/tokens/admin.token" | sed 's/^/    /' || fail "generic gRPC client (grpcio-reflection) against the broker"
for svc in broker:gallop_broker_chunks_accepted_total learner:gallop_learner_iteration actor:gallop_actor_env_steps_total; do
  ip=$(docker inspect -f '{{range .NetworkSettings.Networks}}{{.IPAddress}}{{end}}' "$(cid "${svc%%:*}")")
  python3 -c 'import sys, urllib.request; sys.stdout.write(urllib.request.urlopen(sys.argv[1], timeout=5).read().decode())' "http://$ip:9100/metrics" > "/tmp/$proj.metrics" && grep -q "^${svc#*:} " "/tmp/$proj.metrics" || fail "${svc%%:*}: no ${svc#*:} on http://$ip:9100/metrics"
done
say "1. metrics: broker, learner and actor serve /metrics on port 9100 of the private network"
logs_have "$(cid deploy)" "accepting snapshots signed by" || fail "the deploy agent does not pin the signing key"
# The learner's promotion gate ([promotion] in cluster/test.toml) promotes on its own, as the
# learner role, and the registry says so.
learner_promoted() {
  "$bin" policies --broker "$url" "${sec[@]}" 2>/dev/null > "/tmp/$proj.promoted" || return 1
  python3 - "/tmp/$proj.promoted" <<'PY'
import json, sys
rows = [json.loads(l) for l in open(sys.argv[1])]
p = [r for r in rows if "promoted" in r["tags"] and (r.get("promotion") or {}).get("by") == "learner"]
sys.exit(0 if p else 1)
PY
}
s=$(wait_for 180 "the learner's first promotion" learner_promoted)
promo=$(python3 -c 'import json,sys; r=[json.loads(l) for l in open(sys.argv[1])]; p=[x for x in r if "promoted" in x["tags"]][0]; print("v%d (iteration %d, score %.3f)" % (p["version"], p["iteration"], p["promotion"]["score"]))' "/tmp/$proj.promoted")
say "1. promotion: the learner's gate promoted $promo ${s}s later, recorded by the broker as by learner"
denied=$(broker_stat denied_by_reason)
say "1. security: TLS on every link, tokens per role, signed snapshots pinned by the deploy agent; refused so far: $denied"

# --- 2. actors killed ---------------------------------------------------------------------
a1=$(cid actor 1); a2=$(cid actor 2)
docker kill "$a1" >/dev/null
n=$(last_iteration)
s=$(wait_for 120 "training to go on with one actor down" iterations_past $((n + 2)))
say "2. docker kill actor 1: training went on (iteration $(last_iteration) ${s}s later)"
docker start "$a1" >/dev/null
ids=$(actor_ids "$a1" | sort -u | wc -l)
s=$(wait_for 60 "actor 1 to start again with a new id" bash -c "[ \$(docker logs $a1 2>&1 | grep -c ': started') -ge 2 ]")
[ "$(actor_ids "$a1" | sort -u | wc -l)" -ge 2 ] || fail "actor 1 restarted with its old id"
say "2. actor 1 started again with a new id: $(actor_ids "$a1" | tr '\n' ' ')"
r0=$(restarts "$a2")
kill -9 "$(docker inspect -f '{{.State.Pid}}' "$a2")"
s=$(wait_for 60 "the restart policy to bring the crashed actor 2 back" bash -c "[ \$(docker inspect -f '{{.RestartCount}}' $a2) -gt $r0 ] && [ \$(docker inspect -f '{{.State.Running}}' $a2) = true ]")
s2=$(wait_for 60 "the crashed actor to log its new id" bash -c "[ \$(docker logs $a2 2>&1 | grep -c ': started') -ge 2 ]")
[ "$(actor_ids "$a2" | sort -u | wc -l)" -ge 2 ] || fail "actor 2 came back with its old id"
s3=$(wait_for 60 "3 actor streams" stat_above ingest_streams 2)
n=$(last_iteration)
wait_for 60 "training after the actors rejoined" iterations_past $((n + 1)) >/dev/null
say "2. actor 2 crashed (kill -9 from the host): restarted by its policy after ${s}s, new id, 3 streams again after $((s + s2 + s3))s at most"

# --- 3. partition of the learner ----------------------------------------------------------
learner=$(cid learner)
net="${proj}_gallop"
lr0=$(restarts "$learner"); started0=$(docker inspect -f '{{.State.StartedAt}}' "$learner")
n=$(last_iteration)
docker network disconnect "$net" "$learner"
t_cut=$(date +%s)
sleep 10
during=$(last_iteration)
docker network connect --alias learner "$net" "$learner"
s=$(wait_for 120 "the learner to pull again after the partition" iterations_past $((during + 2)))
[ "$(restarts "$learner")" = "$lr0" ] && [ "$(docker inspect -f '{{.State.StartedAt}}' "$learner")" = "$started0" ] || fail "the learner restarted during the partition"
check_consecutive >/dev/null || fail "$(check_consecutive 2>&1)"
say "3. partition: learner cut off 10 s at iteration $n (reached $during meanwhile), training again ${s}s after reconnecting; no restart; $(check_consecutive)"

# --- 4. broker SIGKILL + 6. the deploy agent through it -----------------------------------
deploy=$(cid deploy)
wait_for 60 "the deploy agent to run its policy" bash -c "docker logs $deploy 2>&1 | grep -q -- '-> Policy'" >/dev/null
pin=$(tag_newest pinned) || fail "could not tag a version"
pin_v=${pin% *}; pin_sha=${pin#* }
v_before=$(broker_stat latest_version)
deploy_seen_before=$(docker logs "$deploy" 2>&1 | grep -o 'snapshot v[0-9]* verified' | tail -1 | tr -dc 0-9 || true)
docker kill -s KILL "$(cid broker)" >/dev/null
t_kill=$(date +%s)
sleep 5
docker start "$(cid broker)" >/dev/null
s=$(wait_for 60 "the broker to be healthy again" "$bin" health "$url" "${sec[@]}")
"$bin" policies --broker "$url" "${sec[@]}" --verify > /tmp/$proj.policies || fail "registry verification after the broker's SIGKILL: $(cat /tmp/$proj.policies)"
python3 - "$pin_v" "$pin_sha" /tmp/$proj.policies <<'PY' || fail "the pinned tag did not survive the broker's SIGKILL"
import json, sys
v, sha, path = int(sys.argv[1]), sys.argv[2], sys.argv[3]
rows = [json.loads(l) for l in open(path)]
assert all(r["verified"] for r in rows), rows
pinned = [r for r in rows if "pinned" in r["tags"]]
assert pinned and pinned[0]["version"] == v and pinned[0]["sha256"] == sha, (v, sha, pinned)
assert any("latest" in r["tags"] for r in rows)
PY
nver=$(wc -l < /tmp/$proj.policies)
n=$(last_iteration)
s2=$(wait_for 120 "training again after the broker restart" iterations_past $((n + 1)))
s3=$(wait_for 60 "3 actor streams after the broker restart" stat_above ingest_streams 2)
[ "$(broker_stat latest_version)" -gt "$v_before" ] || fail "no new version after the broker restart"
say "4. broker SIGKILL: healthy ${s}s after start; registry intact ($nver versions, every sha256 verified, tag pinned -> v$pin_v kept); learner training again ${s2}s later, 3 actor streams $((s2 + s3))s at most"

# --- 5. learner SIGKILL ------------------------------------------------------------------
n_before=$(last_iteration)
docker kill -s KILL "$learner" >/dev/null
docker start "$learner" >/dev/null
s=$(wait_for 120 "the learner to resume and train" iterations_past "$n_before")
logs_have "$learner" 'resuming the run in /data/run' || fail "the restarted learner did not resume from its volume"
check_consecutive >/dev/null || fail "after the learner's restart: $(check_consecutive 2>&1)"
first_resumed=$(docker logs "$learner" 2>&1 | grep -o 'resumed .* at iteration [0-9]*' | tail -1 | grep -o '[0-9]*$' || true)
v_now=$(broker_stat latest_version)
s2=$(wait_for 60 "a publish from the resumed learner" stat_above latest_version "$v_now")
say "5. learner SIGKILL after iteration $n_before: resumed from checkpoint iteration ${first_resumed:-?} (not 0), past $n_before ${s}s after start, publishing again; $(check_consecutive)"

# --- 6. the robot side -------------------------------------------------------------------
[ "$(restarts "$deploy")" = 0 ] || fail "the deploy agent restarted"
newer=$(tag_newest robot-test) || fail "could not tag a version"
newer=${newer% *}
s=$(wait_for 60 "the deploy agent to verify the snapshot tagged after the broker restart" bash -c "docker logs $deploy 2>&1 | grep -q 'snapshot v$newer verified'")
seen=$newer
# The agent drives the robot as long as the sim-robot is under SDK control with fresh joint
# commands (its watchdog damps it 1 s after the last one): its reports every 5 s must say
# Sdk, with the command count rising, across the broker's outage and until now.
phases=$(docker logs "$deploy" 2>&1 | grep -o ' -> [A-Za-z]*' | tr -d ' >-' | tr '\n' ' ')
[ "$phases" = "StandUp Policy " ] || fail "the deploy agent's phases were: $phases (expected StandUp Policy): $(docker logs "$deploy" 2>&1 | grep 'Policy -> ' | cut -c1-140 | head -3)"
robot=$(cid sim-robot)
docker logs "$robot" > "/tmp/$proj.robot.log" 2>&1
robot_note=$(python3 - "$t_kill" "/tmp/$proj.robot.log" <<'PY'
import datetime, re, sys
t_kill, path = float(sys.argv[1]), sys.argv[2]
rows = []
for m in re.finditer(r"^(\S+?)(?:\.\d+)?Z .*sim-robot: (\w+), base height ([0-9.]+) m.*?, (\d+) joint commands", open(path).read(), re.M):
    t = datetime.datetime.fromisoformat(m.group(1)).replace(tzinfo=datetime.timezone.utc).timestamp()
    rows.append((t, m.group(2), float(m.group(3)), int(m.group(4))))
assert rows, "no sim-robot reports"
first = next((i for i, r in enumerate(rows) if r[1] == "Sdk"), None)
assert first is not None, "the robot was never under SDK control"
driven = rows[first:]
around = [r for r in driven if r[0] > t_kill - 5]
assert len(around) >= 3, f"too few sim-robot reports after the broker's SIGKILL: {around}"
assert all(r[1] == "Sdk" for r in driven), [r[:2] for r in driven if r[1] != "Sdk"]
assert all(r[2] > 0.2 for r in driven[1:]), f"the robot went down: {[r[2] for r in driven]}"
assert all(b[3] > a[3] for a, b in zip(driven, driven[1:])), "joint commands stopped"
rate = (around[-1][3] - around[0][3]) / (around[-1][0] - around[0][0])
print(f"sim-robot: {len(around)} reports since the broker's SIGKILL, all under SDK control, {rate:.0f} joint commands/s, base height {around[-1][2]:.3f} m")
PY
) || fail "the sim-robot was not driven throughout: $robot_note $(tail -3 "/tmp/$proj.robot.log")"
say "6. deploy agent: StandUp -> Policy and no other phase (no damping, no restart); had v$deploy_seen_before before the broker's SIGKILL, verified v$seen after it (held for the next safe swap); $robot_note"
# --- 7. graceful stop --------------------------------------------------------------------
# SIGTERM within each service's stop_grace_period: exit code 0 (137 would mean killed at the
# deadline); the learner's last checkpoint is the last iteration it logged.
t0=$(date +%s)
dc stop >/dev/null 2>&1
stop_s=$(( $(date +%s) - t0 ))
codes=""
for c in $(dc ps -q); do
  codes="$codes $(docker inspect -f '{{.Name}}={{.State.ExitCode}}' "$c" | sed 's|^/'"$proj"'_||')"
done
for c in $codes; do [ "${c##*=}" = 0 ] || fail "not a graceful stop: $codes"; done
ckpt=$(docker cp "$learner":/data/run/checkpoints/latest.bin - | tar -xO | python3 -c '
import json, struct, sys
b = sys.stdin.buffer.read()
assert b[:8] == b"GALLOPCK", "not a checkpoint"
(n,) = struct.unpack("<Q", b[8:16])
print(json.loads(b[16:16 + n])["iteration"])')
[ "$ckpt" = "$(last_iteration)" ] || fail "the learner's last checkpoint is iteration $ckpt, its last logged iteration $(last_iteration)"
say "7. docker-compose stop: every container exited 0 within ${stop_s}s (${codes# }); the learner's checkpoint is its last iteration ($ckpt)"

# --- 8. a fresh clone: no credentials given ----------------------------------------------
# `docker-compose up` with no GALLOP_SECRETS: the `secrets` service makes this cluster's own
# random credentials in its volume, the broker starts secure on them, the log says where the
# admin token is, and a restart keeps them.
fresh="${proj}fresh"
dcf() { env -u GALLOP_SECRETS "${compose_bin[@]}" -p "$fresh" -f "$root/compose.yaml" "$@"; }
fresh_dir=$(mktemp -d "/tmp/$fresh.host.XXXX")
dcf up -d broker >/dev/null 2>&1 || { dcf up -d broker; fail "fresh clone: docker-compose up broker"; }
fresh_secrets=$(dcf ps -q secrets)
logs_have "$fresh_secrets" "made fresh credentials" || fail "fresh clone: the secrets service did not make credentials: $(docker logs "$fresh_secrets" 2>&1 | tail -3)"
logs_have "$fresh_secrets" "tokens/admin.token" || fail "fresh clone: its log does not say where the admin token is"
mkdir -p "$fresh_dir/tokens"
wait_for 60 "the fresh broker's CA" docker cp "$(dcf ps -q broker)":/secrets/ca.pem "$fresh_dir/ca.pem" >/dev/null
docker cp "$(dcf ps -q broker)":/secrets/tokens/admin.token "$fresh_dir/tokens/admin.token"
host_config "$fresh_dir"
s=$(wait_for 60 "the fresh broker to be healthy" "$bin" health "$url" --config "$fresh_dir/host.toml")
"$bin" stats --broker "$url" --config "$fresh_dir/host.toml" >/dev/null || fail "fresh clone: the admin token does not open the broker"
cmp -s "$fresh_dir/ca.pem" "$secrets/ca.pem" && fail "fresh clone: it used the test's own credentials"
! "$bin" stats --broker "$url" "${sec[@]}" >/dev/null 2>&1 || fail "fresh clone: another cluster's admin token opens it"
logs_have "$(dcf ps -q broker)" "listening on" || fail "fresh clone: the broker never said it listens"
dcf run --rm -T secrets > "$fresh_dir/again.log" 2>&1 || fail "fresh clone: the secrets service failed on a second start: $(tail -3 "$fresh_dir/again.log")"
grep -q "using the credentials" "$fresh_dir/again.log" || fail "fresh clone: a second start did not keep its credentials: $(tail -3 "$fresh_dir/again.log")"
dcf restart broker >/dev/null 2>&1 || fail "fresh clone: restart"
wait_for 60 "the restarted fresh broker, on the same CA" "$bin" health "$url" --config "$fresh_dir/host.toml" >/dev/null
dcf down -v -t 5 >/dev/null 2>&1
rm -rf "$fresh_dir"
say "8. fresh clone: docker-compose up with no credentials made its own (healthy after ${s}s, secure, admin token found from the log), kept them on restart"

say "PASS in $(( $(date +%s) - t_start ))s"

# Gallop as a cluster of containers on one machine (docker-compose 1.29 and `docker compose`
# v2 both read this file):
#
#   cargo build --release && cluster/image.sh     # the gallop:local image, FROM scratch
#   docker-compose up                             # broker, learner, 2 actors, sim-robot, deploy
#   docker-compose up --scale actor=4             # more actors
#   GALLOP_CONFIG=train/terrain.toml docker-compose up   # another preset (a file under configs/)
#
# The learner's run folder (metrics.jsonl, snapshots, checkpoints) is the `run` volume, the
# broker's registry the `registry` volume; `docker-compose down -v` deletes both. The broker
# is published on 127.0.0.1:${GALLOP_BROKER_PORT:-50051} for `gallop policies`, `gallop
# deploy --broker` and generic gRPC clients (health, reflection). The broker, learner and
# actors serve Prometheus metrics on port 9100 of the private network (GET /metrics).
# cluster/README.md has more.
#
# Secure by default: every gRPC link is TLS with bearer tokens per role, and snapshots are
# signed by the learner and verified by actors and the deploy agent
# (configs/cluster/secure.toml, merged over the preset). The credentials are files mounted
# at /secrets. On a cluster's first start the `secrets` service makes fresh random ones in
# the `secrets` volume, which only its containers read (never fixed or checked-in ones);
# its log says how to copy the admin token and CA out for host-side commands. To use your
# own, name their folder: GALLOP_SECRETS=/path/to/dir docker-compose up (a missing file is
# an error that says what to run), e.g. test ones made with
#
#   gallop certs --out DIR && gallop keygen --out DIR
#   chmod -R a+rX DIR      # the containers run as uid 10001
#
# (a real deployment gives each service only the files its role reads).

x-gallop: &gallop
  image: ${GALLOP_IMAGE:-gallop:local}
  environment:
    GALLOP_LOG: ${GALLOP_LOG:-info}
  networks: [gallop]

services:
  # The credentials every service reads, before any starts: a given folder
  # (GALLOP_SECRETS) is checked, the cluster's own volume filled on its first start.
  secrets:
    <<: *gallop
    command: ["cluster-secrets", "--dir", "/secrets", "--given", "${GALLOP_SECRETS:-}"]
    volumes:
      - ${GALLOP_SECRETS:-secrets}:/secrets
    restart: "no"

  broker:
    <<: *gallop
    command: ["broker", "--config", "/configs/${GALLOP_CONFIG:-train/flat.toml}", "--config", "/configs/cluster/secure.toml", "--listen", "0.0.0.0:50051", "--registry", "/data/registry", "--metrics-listen", "0.0.0.0:9100"]
    volumes:
      - ./configs:/configs:ro
      - ${GALLOP_SECRETS:-secrets}:/secrets:ro
      - registry:/data/registry
    depends_on:
      secrets:
        condition: service_completed_successfully
    ports:
      - "127.0.0.1:${GALLOP_BROKER_PORT:-50051}:50051"
    healthcheck:
      test: ["CMD", "/usr/local/bin/gallop", "health", "https://127.0.0.1:50051", "--config", "/configs/cluster/secure.toml"]
      interval: 2s
      timeout: 5s
      retries: 15
      start_period: 5s
    restart: unless-stopped
    stop_grace_period: 15s

  learner:
    <<: *gallop
    # --auto-resume: a restarted learner continues from the checkpoint on its volume.
    command: ["learner", "--broker", "https://broker:50051", "--config", "/configs/${GALLOP_CONFIG:-train/flat.toml}", "--config", "/configs/cluster/secure.toml", "--run-dir", "/data/run", "--auto-resume", "--metrics-listen", "0.0.0.0:9100"]
    volumes:
      - ./configs:/configs:ro
      - ${GALLOP_SECRETS:-secrets}:/secrets:ro
      - run:/data/run
    depends_on:
      secrets:
        condition: service_completed_successfully
      broker:
        condition: service_healthy
    # A crash (non-zero exit) restarts it; a finished run (exit 0) stays finished.
    restart: on-failure
    # SIGTERM: the learner finishes its update and writes a checkpoint.
    stop_grace_period: 60s

  actor:
    <<: *gallop
    # No --seed: each replica (and each restart) draws a fresh seed and a new actor id.
    # Episodes (actor.record_every) go to the learner's run folder: episodes/ beside its
    # metrics.jsonl and tb/.
    command: ["actor", "--broker", "https://broker:50051", "--config", "/configs/${GALLOP_CONFIG:-train/flat.toml}", "--config", "/configs/cluster/secure.toml", "--metrics-listen", "0.0.0.0:9100", "--record-dir", "/data/run/episodes"]
    volumes:
      - ./configs:/configs:ro
      - ${GALLOP_SECRETS:-secrets}:/secrets:ro
      - run:/data/run
    depends_on:
      secrets:
        condition: service_completed_successfully
      broker:
        condition: service_healthy
    scale: 2
    restart: unless-stopped
    stop_grace_period: 15s
    # On a machine they share, the learner and the robot side get the CPU first.
    cpu_shares: 256

  # The robot side: a simulated Lite3 behind the MotionSDK UDP protocol, and the deploy
  # agent driving it with the snapshot `promoted` names: only a snapshot that passed the
  # learner's evaluation gate ([promotion]) or `gallop promote` gets there
  # (GALLOP_DEPLOY_TAG picks another tag).
  sim-robot:
    <<: *gallop
    command: ["sim-robot", "--listen", "0.0.0.0:43893", "--state-to", "deploy:43897"]
    restart: unless-stopped
    stop_grace_period: 5s
    cpu_shares: 4096

  deploy:
    <<: *gallop
    # --max-state-age-ms: the real robot's rule is 50 ms (the default). This robot is a
    # simulation sharing the machine's cores with training, where starting and stopping
    # containers has delayed its state by 50 ms on 2 cores; 250 ms still damps a lost robot
    # well inside its own 1 s watchdog.
    command: ["deploy", "--broker", "https://broker:50051", "--config", "/configs/cluster/secure.toml", "--tag", "${GALLOP_DEPLOY_TAG:-promoted}", "--robot", "sim-robot:43893", "--state-listen", "0.0.0.0:43897", "--max-state-age-ms", "250"]
    volumes:
      - ./configs:/configs:ro
      - ${GALLOP_SECRETS:-secrets}:/secrets:ro
    depends_on:
      secrets:
        condition: service_completed_successfully
      broker:
        condition: service_healthy
      sim-robot:
        condition: service_started
    restart: unless-stopped
    # SIGTERM: damping, then control given back to the robot.
    stop_grace_period: 10s
    cpu_shares: 4096

networks:
  gallop: {}

volumes:
  secrets: {}
  registry: {}
  run: {}

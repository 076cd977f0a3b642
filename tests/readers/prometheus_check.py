"""Asks a real Prometheus (which scraped `gallop train --metrics-listen` every second) for
the series each part of the process exports, through its HTTP API.

    python tests/readers/prometheus_check.py http://127.0.0.1:PROM_PORT"""
import json
import sys
import time
import urllib.parse
import urllib.request

SERIES = [
    'up{job="gallop"}',
    "gallop_learner_iteration",
    "gallop_learner_samples_total",
    'gallop_learner_reward{term="tracking_lin_vel"}',
    'gallop_learner_loss{term="kl"}',
    "gallop_learner_update_seconds_count",
    'gallop_learner_update_seconds_bucket{le="+Inf"}',
    "gallop_learner_tracking_fraction",
    "gallop_broker_chunks_accepted_total",
    "gallop_broker_connected_actors",
    "rate(gallop_broker_ingest_bytes_total[5s])",
    "gallop_broker_snapshots_published_total",
    "gallop_actor_env_steps_total",
    "gallop_actor_inference_seconds_total",
    "gallop_actor_physics_seconds_total",
    "gallop_actor_blocked_seconds_total",
    'gallop_learner_time_per_sample_us{part="physics"}',
    'gallop_learner_time_per_sample_us{part="update"}',
    'gallop_learner_time_per_sample_us{part="rollout_cpu"}',
]


def query(base, q):
    url = f"{base}/api/v1/query?" + urllib.parse.urlencode({"query": q})
    with urllib.request.urlopen(url, timeout=5) as r:
        body = json.load(r)
    assert body["status"] == "success", body
    return body["data"]["result"]


def main(base):
    deadline = time.time() + 90
    missing = SERIES
    while time.time() < deadline:
        try:
            got = {q: query(base, q) for q in SERIES}
        except OSError:
            got = {}
        missing = [q for q in SERIES if not got.get(q) or float(got[q][0]["value"][1]) <= 0]
        if not missing:
            break
        time.sleep(1)
    if missing:
        sys.exit(f"prometheus: no positive value for {missing}")
    v = lambda q: float(got[q][0]["value"][1])
    print(f"prometheus: {len(SERIES)} series scraped: iteration {v('gallop_learner_iteration'):.0f}, "
          f"{v('gallop_broker_chunks_accepted_total'):.0f} chunks accepted, "
          f"ingest {v('rate(gallop_broker_ingest_bytes_total[5s])') / 1e6:.1f} MB/s, "
          f"{v('gallop_actor_env_steps_total'):.0f} env-steps")


if __name__ == "__main__":
    main(sys.argv[1])

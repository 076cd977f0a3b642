"""Reads a run folder's TensorBoard event files with TensorBoard's own EventAccumulator and
checks them against metrics.jsonl: every scalar of every line, at step = iteration, under
the tag legged_gym users expect, exactly once (a resumed run's redone iterations replace
the old ones), and the config as a text summary.

    python tests/readers/tensorboard_check.py RUN_DIR"""
import json
import math
import sys

from tensorboard.backend.event_processing.event_accumulator import EventAccumulator


def tag(key):
    """The mapping of gallop_learner::tensorboard::tag, written out again."""
    head, _, rest = key.partition(".")
    if head == "iteration":
        return None
    groups = {"loss": "Loss/", "reward": "Episode/rew_", "terminations": "Episode/termination_", "diag": "Train/",
              "terrain_level": "Curriculum/level_", "curriculum": "Curriculum/", "psnet": "PSNet/", "broker": "Perf/broker_"}
    if head in groups:
        return groups[head] + rest
    if head in ("mean_episode_return", "mean_episode_length", "episodes"):
        return "Episode/" + head
    if head == "mean_reward":
        return "Train/mean_reward"
    return "Perf/" + head if not rest else f"Train/{key}"


def flatten(v, prefix=""):
    if isinstance(v, dict):
        for k, x in v.items():
            yield from flatten(x, f"{prefix}.{k}" if prefix else k)
    elif isinstance(v, (int, float)) and not isinstance(v, bool):
        yield prefix, float(v)


def main(run_dir):
    lines = [json.loads(l) for l in open(f"{run_dir}/metrics.jsonl")]
    ea = EventAccumulator(f"{run_dir}/tb", size_guidance={"scalars": 0, "tensors": 0})
    ea.Reload()
    scalars = {t: {e.step: e.value for e in ea.Scalars(t)} for t in ea.Tags()["scalars"]}
    counts = {t: len(ea.Scalars(t)) for t in ea.Tags()["scalars"]}
    checked = 0
    for line in lines:
        it = line["iteration"]
        for key, value in flatten(line):
            t = tag(key)
            if t is None:
                continue
            got = scalars.get(t, {}).get(it)
            assert got is not None, f"{t} (from {key}) missing at step {it}"
            assert math.isclose(got, value, rel_tol=1e-6, abs_tol=1e-6 * max(1.0, abs(value))) or math.isclose(got, float(f"{value:.7g}"), rel_tol=1e-6), f"{t} at step {it}: {got} != {value}"
            checked += 1
    its = [l["iteration"] for l in lines]
    for t, n in counts.items():
        assert n <= len(its), f"{t}: {n} events for {len(its)} iterations (a redone iteration counted twice?)"
    assert sorted(scalars["Loss/surrogate"]) == its, (sorted(scalars["Loss/surrogate"]), its)
    assert "config" in ea.Tags()["tensors"], ea.Tags()
    text = ea.Tensors("config")[-1].tensor_proto.string_val[0].decode()
    assert "[learner]" in text, text[:200]
    print(f"tensorboard: {checked} scalars of {len(lines)} iterations ({its[0]}..{its[-1]}) under {len(scalars)} tags match metrics.jsonl; config text {len(text)} chars")


if __name__ == "__main__":
    main(sys.argv[1])

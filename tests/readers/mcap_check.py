"""Reads a Gallop MCAP episode the way Foxglove's users script it: Python's `mcap` reader with
`mcap-protobuf-support` decoding each channel from the schema stored in the file.

Checks that every channel decodes, that the topics are the ones the recorder promises, and
that the joint series and base pose equal what the simulation reported at the same times
(`expected.json`, written by the Rust test `tests/runs/record.rs` beside `episode.mcap`).

    python mcap_check.py FIXTURE_DIR
"""
import json
import math
import sys
from collections import Counter
from pathlib import Path

from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory


def main(fixture: Path) -> None:
    expected = json.loads((fixture / "expected.json").read_text())
    counts = Counter()
    joints, bases, logs = [], [], []
    with open(fixture / "episode.mcap", "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None, "the file has a summary (indexed)"
        channels = {c.topic: c for c in summary.channels.values()}
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=True):
            counts[channel.topic] += 1
            t = message.log_time * 1e-9
            name = schema.name
            if name == "foxglove.JointStates":
                joints.append((t, [j.position for j in decoded.joints]))
                assert len(decoded.joints) == 12
            elif name == "foxglove.FrameTransforms":
                base = decoded.transforms[0]
                assert (base.parent_frame_id, base.child_frame_id) == ("world", "TORSO")
                bases.append((t, [base.translation.x, base.translation.y, base.translation.z]))
            elif name == "foxglove.RawImage":
                assert decoded.encoding == "32FC1"
                assert len(decoded.data) == decoded.width * decoded.height * 4
            elif name == "foxglove.Log":
                logs.append(decoded.message)
            elif name == "gallop.record.Reward":
                assert len(decoded.terms) == expected["reward_terms"], f"{len(decoded.terms)} reward terms"
    assert sorted(channels) == sorted(expected["topics"]), f"topics {sorted(channels)}"
    for topic in channels:
        assert counts[topic] > 0, f"{topic}: no message decoded"
        assert counts[topic] == summary.statistics.channel_message_counts[channels[topic].id], topic

    n = len(expected["t"])
    assert len(joints) == n, f"{len(joints)} joint states, {n} simulated steps"
    worst = 0.0
    for (t, q), te, qe in zip(joints, expected["t"], expected["q"]):
        assert abs(t - te) < 1e-6, f"joint sample at {t} s, simulated at {te} s"
        worst = max(worst, max(abs(a - b) for a, b in zip(q, qe)))
    # The recording stores float64 copies of the simulation's float32 values.
    assert worst < 1e-6, f"joint positions differ from the simulation by {worst}"
    for (t, p), pe in zip(bases, expected["pos"]):
        assert all(math.isclose(a, b, abs_tol=1e-6) for a, b in zip(p, pe)), f"base at {t}: {p} vs {pe}"
    ends = sum(m.startswith("episode ended") for m in logs)
    assert ends == expected["episode_ends"], f"{ends} episode-end logs, {expected['episode_ends']} ends"
    print(f"mcap: {sum(counts.values())} messages on {len(channels)} channels decoded; {n} joint samples equal the simulation's (max diff {worst:.1e})")


if __name__ == "__main__":
    main(Path(sys.argv[1]))

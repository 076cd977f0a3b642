"""onnxruntime peer for `gallop bench inference`: runs the same ONNX snapshot at batch 1 on
one thread (the deploy path) and prints the median latency per call as JSON."""
import json
import sys
import time

import numpy as np
import onnxruntime as ort


def main():
    args = json.loads(sys.argv[1])
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    sess = ort.InferenceSession(args["onnx"], so, providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(0)
    feeds = {}
    for i in sess.get_inputs():
        shape = [1 if (d is None or isinstance(d, str)) else d for d in i.shape]
        feeds[i.name] = rng.standard_normal(shape).astype(np.float32)
    for _ in range(20):
        sess.run(None, feeds)
    times = []
    for _ in range(args["iters"]):
        t0 = time.perf_counter()
        sess.run(None, feeds)
        times.append(time.perf_counter() - t0)
    times.sort()
    print(json.dumps({"median_s": times[len(times) // 2], "onnxruntime": ort.__version__}))


if __name__ == "__main__":
    main()

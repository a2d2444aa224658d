"""Which wire encoding: encode + decode cost and size of the tick's messages, per candidate.

Candidates that MCAP and Foxglove both understand without generated code: JSON (orjson,
stdlib json) with a JSON Schema. msgpack is measured as a binary reference Foxglove cannot show.
Prints one line per candidate and message, and each candidate's ratio to orjson.

    .venv/bin/python bench/encoding.py
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))   # tests.samples, from a fresh clone too

from bus.codec import decode, encode
from bus.messages import JointCommand, SensorFrame, StateEstimate, Status
from bus.records import build, to_builtin
from tests.samples import sample_message

N = 20_000


def _time(fn, n: int = N) -> tuple[float, float]:
    for _ in range(500):
        fn()
    samples = []
    for _ in range(n):
        t0 = time.perf_counter_ns()
        fn()
        samples.append(time.perf_counter_ns() - t0)
    arr = np.asarray(samples) / 1e3
    return float(np.percentile(arr, 50)), float(np.percentile(arr, 99))


def _stdlib_encode(msg) -> bytes:
    data = to_builtin(msg)
    return json.dumps({k: v.tolist() if isinstance(v, np.ndarray) else v for k, v in data.items()}).encode()


def main() -> None:
    try:
        import msgpack
    except ImportError:
        msgpack = None
    results: dict[str, float] = {}
    for msg_type in (SensorFrame, JointCommand, StateEstimate, Status):
        msg = sample_message(msg_type)
        payload = encode(msg)
        std_payload = _stdlib_encode(msg)
        candidates = {
            "orjson": (lambda m=msg: encode(m), lambda p=payload, t=msg_type: decode(t, p), len(payload)),
            "json": (lambda m=msg: _stdlib_encode(m),
                     lambda p=std_payload, t=msg_type: build(t, json.loads(p), t.__name__),
                     len(std_payload)),
        }
        if msgpack is not None:
            packed = msgpack.packb(json.loads(_stdlib_encode(msg)))
            candidates["msgpack"] = (
                lambda m=msg: msgpack.packb(json.loads(_stdlib_encode(m))),
                lambda p=packed, t=msg_type: build(t, msgpack.unpackb(p), t.__name__),
                len(packed),
            )
        for name, (enc, dec, size) in candidates.items():
            e50, e99 = _time(enc)
            d50, d99 = _time(dec)
            results[f"{name}/{msg_type.__name__}"] = e50 + d50
            print(f"{name:8s} {msg_type.__name__:14s} encode p50 {e50:6.1f} p99 {e99:6.1f} us  "
                  f"decode p50 {d50:6.1f} p99 {d99:6.1f} us  size {size} B")
    for name in ("json", "msgpack"):
        keys = [k for k in results if k.startswith(name + "/")]
        if keys:
            ratio = np.mean([results[k] / results["orjson/" + k.split("/")[1]] for k in keys])
            print(f"ratio {name} / orjson (encode+decode p50, mean over messages): {ratio:.2f}")


if __name__ == "__main__":
    main()

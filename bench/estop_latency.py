"""E-stop latency: console key to the damping command leaving the daemon, processes over Zenoh.

`locokit console` runs on a pseudo-terminal, as over SSH, and this bench types into it; the daemon
(`locokit run`) and the bridge (`locokit sim`) run in their own processes. A probe in this process
subscribes to the daemon's `joint_command`: latency = the first damping command (kp = 0) arriving
after the key was typed, minus the typing, on one clock (this process's monotonic clock), so it
includes the console reading its terminal and the way back to this process. Each cycle: reset
(r, y), stand (s), wait a random 0-20 ms so keys land at every phase of the tick, then space.

Baseline in the same run: `s` (stand) from idle, which the daemon takes at its next tick, key to
the first stiff command. Target (issue 5): e-stop p99 <= 25 ms.

    .venv/bin/python bench/estop_latency.py [--count 200]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bus.messages import Event, JointCommand, ModeRequest, Status  # noqa: E402
from tests.deploy.processes import Probe, console, locokit, stop, write_config  # noqa: E402

TARGET_MS = 25.0


def _wait(condition, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.001)


def measure(probe: Probe, operator, count: int, rng: np.random.Generator) -> tuple[list[float], ...]:
    status = probe.watch("status", Status)
    commands = probe.watch("joint_command", JointCommand)
    requests = probe.watch("mode", ModeRequest)
    events = probe.watch("events", Event)

    def mode() -> str | None:
        return status[-1][1].mode if status else None

    def first_after(t0: float, stiff: bool) -> float | None:
        """Arrival of the first command after t0 that is stiff (kp > 0) or damping (kp = 0)."""
        return next((t for t, c in list(commands) if t > t0 and bool(np.all(c.kp > 0)) == stiff), None)

    def latency(key: bytes, stiff: bool) -> tuple[float, float]:
        """(when the key was typed, seconds from then to the command's arrival)."""
        typed = time.monotonic()
        operator.type_keys(key)
        _wait(lambda: first_after(typed, stiff) is not None, 5, f"the command after {key!r}")
        return typed, first_after(typed, stiff) - typed

    estop, stand, console_part = [], [], []
    _wait(lambda: status and status[-1][1].operator == "bench-console", 30, "the console in charge")
    for _ in range(count):
        if mode() == "damp":
            operator.type_keys(b"r")
            time.sleep(0.05)
            operator.type_keys(b"y")
            try:
                _wait(lambda: mode() == "idle", 5, "idle after reset")
            except TimeoutError as exc:
                refused = [e.detail for _, e in list(events) if e.kind == "refused"][-1:]
                raise TimeoutError(f"{exc}; last refusal: {refused}") from None
        time.sleep(0.05 + rng.uniform(0.0, 0.02))
        stand.append(latency(b"s", stiff=True)[1])
        _wait(lambda: mode() == "stand", 5, "stand")
        time.sleep(0.1 + rng.uniform(0.0, 0.02))
        typed, seconds = latency(b" ", stiff=False)
        estop.append(seconds)
        # the probe hears the console directly only once gossip has introduced them
        heard = next((t for t, r in list(requests) if t > typed and r.mode == "damp"), None)
        if heard is not None:
            console_part.append(heard - typed)
        _wait(lambda: mode() == "damp", 5, "damp")
    return estop, stand, console_part


def _line(name: str, ms: np.ndarray) -> str:
    return (f"{name:<36s} p50 {np.percentile(ms, 50):6.2f}  p99 {np.percentile(ms, 99):6.2f}  "
            f"max {ms.max():6.2f} ms  (n={len(ms)})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--count", type=int, default=200, help="e-stops to measure (default 200)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        cfg = write_config(Path(tmp))
        sim = locokit("sim", "--config", str(cfg))
        daemon = locokit("run", "--config", str(cfg), "--mode", "idle", "--duration", "3600", "--quiet")
        probe = Probe(cfg)
        first = probe.watch("status", Status)
        _wait(lambda: bool(first), 30, "the daemon")
        # Started once the probe is connected, so gossip introduces the console to the probe too.
        operator = console(cfg, "bench-console")
        try:
            estop, stand, console_part = measure(probe, operator, args.count, np.random.default_rng(args.seed))
        finally:
            probe.close()
            errors = stop(operator, daemon, sim)
    e, s, c = np.array(estop) * 1e3, np.array(stand) * 1e3, np.array(console_part) * 1e3
    print(_line("e-stop: key -> damping command", e))
    print(_line("  of which key -> damp request on bus", c))
    print(_line("baseline: stand key -> stand command", s))
    print(f"ratio e-stop / baseline (p50)            {np.percentile(e, 50) / np.percentile(s, 50):.2f}")
    print(f"e-stop p99 / target {TARGET_MS:.0f} ms                  {np.percentile(e, 99) / TARGET_MS:.2f}")
    if any("Traceback" in err for err in errors):
        print("\n".join(errors), file=sys.stderr)


if __name__ == "__main__":
    main()

"""CAN bus load and command timing at 50 Hz: the CAN bridge against `locokit emulate-can` in another process.

Figures: per bus, the wire time of every frame the bridge sent and received per second, as a share of
the bus (load %), against the theoretical figure for the same traffic (per tick and motor: a state poll
and a command of 8 bytes, two replies of 6; 135 / 115 bits with worst-case stuffing); the round trip
of a read (the poll's first frame to the last reply); write(): the call to its last frame on a bus; the
tick's start (read() called) to the last command frame, without a policy's compute; the emulator's
physics rate against real time. Then, against a fresh emulator, the daemon itself (`locokit run`'s
run_daemon, SCHED_FIFO where allowed) walking the run config's policy on the ekf at 0.4 m/s: the same
figures with the estimator's and the policy's compute in the tick, timed from the tick's deadline; the walk runs
four times, alternating the config's poll lead (or `--poll-lead-ms`) and none. The command-timing target (issue
9): all 12 commands out within 2 ms of the tick.

    .venv/bin/python bench/can_bus_load.py [--duration 30] [--no-daemon] [--poll-lead-ms MS]

The buses are udp_multicast on this host (hop limit 0); the emulator runs MuJoCo at 1 kHz in Python.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bus.errors import BridgeError  # noqa: E402
from bus.messages import JointCommand  # noqa: E402
from bus.zenoh_transport import ZenohTransport  # noqa: E402
from deploy.config import load_run_config  # noqa: E402
from deploy.runner import run_daemon  # noqa: E402
from deploy.stack import make_can_bridge  # noqa: E402
from hw_bridge.motor_bus import frame_bits  # noqa: E402

PERIOD_S = 0.02


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _config(folder: Path) -> Path:
    text = (ROOT / "configs" / "a1_hw.toml").read_text()
    text = text.replace('robot = "robots/', f'robot = "{ROOT / "configs" / "robots"}/')
    text = text.replace('policy = "policies/', f'policy = "{ROOT / "configs" / "policies"}/')
    text = text.replace("tcp/127.0.0.1:7447", f"tcp/127.0.0.1:{_free_port()}")
    text = re.sub(r"udp_port = \d+", lambda _: f"udp_port = {_free_port()}", text)
    path = folder / "a1_hw.toml"
    path.write_text(text)
    return path


def _pct(values: list[float]) -> str:
    a = np.asarray(values) * 1e3
    return f"p50 {np.percentile(a, 50):.3f} p99 {np.percentile(a, 99):.3f} max {a.max():.3f} ms"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=30.0, help="seconds of 50 Hz ticks (default 30)")
    p.add_argument("--no-daemon", action="store_true", help="skip the second part (the daemon walking the policy)")
    p.add_argument("--poll-lead-ms", type=float, default=None,
                   help="the daemon walk's poll lead, ms (default: the config's [can] poll_lead_s)")
    args = p.parse_args()
    folder = Path(tempfile.mkdtemp(prefix="can_bus_load_"))
    cfg_path = _config(folder)
    cfg = load_run_config(cfg_path)
    report_path = folder / "emu.json"
    emu = _emulator(cfg_path, args.duration + 30, report_path)
    transport = ZenohTransport(cfg.bus.daemon)
    bridge, imu = make_can_bridge(cfg, transport)
    names = cfg.robot.joint_names
    n = len(names)
    pose = np.array([cfg.robot.default_joint_angles[j] for j in names])
    tick_to_last = []
    try:
        _when_emulator_answers(emu, bridge.open)
        bridge.activate()
        for k in range(50):      # warm-up: one second
            bridge.read()
            bridge.write(JointCommand(t=0.0, tick=k, joint_names=names, q_des=pose, dq_des=np.zeros(n),
                                      kp=np.full(n, 60.0), kd=np.full(n, 2.0), tau_ff=np.zeros(n)))
            time.sleep(PERIOD_S)
        bridge.exchange_s.clear()
        bridge.send_latency_s.clear()
        before = {b: (c.sent_bits, c.received_bits, c.sent) for b, c in bridge.bus.counters.items()}
        ticks = int(args.duration / PERIOD_S)
        t0 = time.monotonic()
        faults = 0
        for k in range(ticks):
            deadline = t0 + k * PERIOD_S
            while time.monotonic() < deadline:
                time.sleep(max(0.0, min(0.001, deadline - time.monotonic())))
            start = time.monotonic()
            faults += bool(bridge.read().bridge_fault)
            bridge.write(JointCommand(t=0.0, tick=k, joint_names=names, q_des=pose, dq_des=np.zeros(n),
                                      kp=np.full(n, 60.0), kd=np.full(n, 2.0), tau_ff=np.zeros(n)))
            tick_to_last.append(time.monotonic() - start)
        elapsed = time.monotonic() - t0
        after = {b: (c.sent_bits, c.received_bits, c.sent) for b, c in bridge.bus.counters.items()}
    finally:
        bridge.close()
        imu.close()
        transport.close()
        emu.terminate()
        emu.wait(timeout=30)
    print(f"can_bus_load: {ticks} ticks at 50 Hz over {elapsed:.1f} s, 4 buses x 3 motors at 1 Mbit/s; "
          f"ticks with a bridge fault: {faults}")
    per_motor_bits = 2 * frame_bits(8) + 2 * frame_bits(6)
    for b, bus in cfg.can.buses.items():
        motors = sum(1 for m in cfg.can.motors.values() if m.bus == b)
        sent_bits = after[b][0] - before[b][0]
        got_bits = after[b][1] - before[b][1]
        load = (sent_bits + got_bits) / elapsed / bus.bitrate
        theory = motors * per_motor_bits / PERIOD_S / bus.bitrate
        print(f"bus_load_{b}: {load * 100:.2f} % (theory {theory * 100:.2f} %, ratio {load / theory:.3f}); "
              f"{(after[b][2] - before[b][2]) / elapsed:.0f} frames/s sent")
    print(f"read_round_trip: {_pct(bridge.exchange_s)}")
    print(f"write_to_last_frame: {_pct(bridge.send_latency_s)}")
    print(f"tick_start_to_last_command: {_pct(tick_to_last)} (read + write, no policy compute)")
    _print_emulator(report_path)
    if not args.no_daemon:
        lead = load_run_config(cfg_path).can.poll_lead_s if args.poll_lead_ms is None else args.poll_lead_ms * 1e-3
        # The config's poll lead against none, alternating: this VM's noise drifts over minutes.
        p99 = {}
        for lead_s in (lead, 0.0, lead, 0.0) if lead > 0 else (0.0,):
            p99.setdefault(lead_s, []).append(_daemon_walk(cfg_path, args.duration, folder / "emu_walk.json", lead_s))
        if len(p99) == 2:
            with_lead, without = np.mean(p99[lead]), np.mean(p99[0.0])
            print(f"tick to last command p99, mean of the runs: poll lead {lead * 1e3:g} ms {with_lead:.3f} ms, "
                  f"none {without:.3f} ms, ratio {with_lead / without:.2f}")
    return 0


def _when_emulator_answers(emu: subprocess.Popen, start, within_s: float = 60.0):
    """start(), again while it is refused because no motor answered: the emulator is still starting (its imports
    and model took 2 to 4 s here, by load). The refusal comes before any motor is enabled, so a retry is clean."""
    deadline = time.monotonic() + within_s
    while True:
        try:
            return start()
        except BridgeError as exc:
            if "no motor was enabled" not in str(exc) or emu.poll() is not None or time.monotonic() > deadline:
                raise
            time.sleep(0.5)


def _emulator(cfg_path: Path, duration_s: float, report_path: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "deploy", "emulate-can", "--config", str(cfg_path), "--duration",
                             str(duration_s), "--report-json", str(report_path)], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def _print_emulator(report_path: Path) -> None:
    if report_path.exists():
        r = json.loads(report_path.read_text())
        run_s = r["wall_time_s"] - (r["released_at_s"] or 0.0)
        print(f"emulator_physics: {r['steps'] / run_s:.0f} steps/s at 1 kHz nominal, {r['real_time_factor']:.4f} x "
              f"real time, {r['skipped_steps']} steps skipped")


def _daemon_walk(cfg_path: Path, duration_s: float, report_path: Path, poll_lead_s: float) -> float:
    """The daemon walking the policy at 0.4 m/s against a fresh emulator; its bridge's timing, and the tick to
    last command p99 (ms)."""
    cfg = load_run_config(cfg_path)
    cfg = dataclasses.replace(cfg, can=dataclasses.replace(cfg.can, poll_lead_s=poll_lead_s))
    emu = _emulator(cfg_path, duration_s + 40, report_path)
    try:
        summary = _when_emulator_answers(emu, lambda: run_daemon(cfg, lockstep=False, duration_s=duration_s + 2.0,
                                                                  twist=(0.4, 0.0, 0.0)))
    finally:
        emu.terminate()
        emu.wait(timeout=30)
    t = summary["timing"]
    print(f"daemon walk, poll lead {poll_lead_s * 1e3:g} ms: {summary['ticks']} ticks (stand ramp, then "
          f"{duration_s:.0f} s of walking at 0.4 m/s, {cfg.daemon.estimator}), fell {summary['fell']}, "
          f"SCHED_FIFO {summary['realtime_scheduling']}, tick compute p50 {t['compute_ms']['p50']:.3f} / p99 "
          f"{t['compute_ms']['p99']:.3f} ms, period error p99 {t['period_error_ms']['p99']:.3f} ms, missed deadlines "
          f"{t['missed_deadlines']}")
    trips = [e for e in summary["events"] if e["kind"] == "trip"]
    print(f"daemon final mode {summary['final_mode']}; trips {len(trips)}"
          + "".join(f"; at {e['t']:.2f} s {e['rule']}: {e['detail']}" for e in trips))
    for name, v in summary["bridge_timing_ms"].items():
        if v["p50"] is not None:   # a prefetched poll has no round trip of its own
            print(f"daemon_{name}: p50 {v['p50']:.3f} p99 {v['p99']:.3f} max {v['max']:.3f} ms")
    v = summary["bridge_timing_ms"]["tick_to_last_command"]
    print(f"target: the 12 commands within 2 ms of the tick (p99): {v['p99']:.3f} ms -> "
          f"{'met' if v['p99'] <= 2.0 else 'NOT met'}")
    _print_emulator(report_path)
    return v["p99"]


if __name__ == "__main__":
    raise SystemExit(main())

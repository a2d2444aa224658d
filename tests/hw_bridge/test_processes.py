"""`locokit emulate-can` and `locokit run --config configs/a1_hw.toml` as two processes over udp_multicast
(frames stay on this host: hop limit 0) and Zenoh on loopback."""

from __future__ import annotations

import json
import re
import subprocess

import pytest

from tests.deploy.processes import ROOT, free_port, locokit, stop
from tests.docs_fields import undocumented


def write_hw_config(tmp_path, name: str = "a1_hw.toml", imu_stale_s: float | None = None):
    """configs/<name> with absolute paths, a free Zenoh port and free UDP ports for the four buses; `imu_stale_s`
    replaces [can.imu] stale_timeout_s."""
    text = (ROOT / "configs" / name).read_text()
    if imu_stale_s is not None:
        text, n = re.subn(r"stale_timeout_s = [\d.]+", f"stale_timeout_s = {imu_stale_s}", text)
        assert n == 1
    text = text.replace('robot = "robots/', f'robot = "{ROOT / "configs" / "robots"}/')
    text = text.replace('policy = "policies/', f'policy = "{ROOT / "configs" / "policies"}/')
    text = text.replace("tcp/127.0.0.1:7447", f"tcp/127.0.0.1:{free_port()}")
    text = re.sub(r"udp_port = \d+", lambda _: f"udp_port = {free_port()}", text)
    path = tmp_path / f"rt_{name}"
    path.write_text(text)
    return path


def test_the_daemon_stands_the_emulated_robot_and_releases_its_motors_on_exit(tmp_path):
    # Once in a full suite here both processes stalled ~0.2 s at once (an IMU reading 186 ms old tripped the stand):
    # the 50 ms staleness rule is tested on its own (test_imu_bus.py), so this run allows a shared host's stall.
    cfg = write_hw_config(tmp_path, imu_stale_s=0.25)
    report = tmp_path / "emu.json"
    emu = locokit("emulate-can", "--config", str(cfg), "--duration", "30", "--report-json", str(report))
    try:
        run = subprocess.run([*locokit_argv(), "run", "--config", str(cfg), "--mode", "stand", "--duration", "4"],
                             cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert run.returncode == 0, run.stderr
        assert "final mode stand" in run.stdout and "trip" not in run.stdout
        assert re.search(r"CAN timing: .*tick to last command p50 [\d.]+ / p99 [\d.]+ ms", run.stdout), run.stdout
    finally:
        errs = stop(emu)
    r = json.loads(report.read_text())
    assert r["enter_motor_mode"] == 12 and r["released_at_s"] is not None, errs
    assert not r["fell_under_control"]    # it sinks only once the daemon damps (kp 0) on its way out
    assert r["firmware_timeouts"] == 0    # the daemon exits motor mode itself; no motor had to time out
    assert not undocumented(r, "hardware.md", dynamic=("frames_received", "replies_sent", "bus_busy_s"))


def test_start_up_with_a_silent_motor_is_refused_before_any_motor_is_enabled(tmp_path):
    cfg = write_hw_config(tmp_path)
    report = tmp_path / "emu.json"
    emu = locokit("emulate-can", "--config", str(cfg), "--duration", "30", "--fault", "silent:RL_hip_joint",
                  "--report-json", str(report))
    try:
        run = subprocess.run([*locokit_argv(), "run", "--config", str(cfg), "--duration", "2"], cwd=ROOT,
                             capture_output=True, text=True, timeout=60)
        assert run.returncode == 2
        assert "BridgeError: CAN start-up refused, no motor was enabled: motor RL_hip_joint (bus leg_rl, id 1): " \
               "no reply" in run.stderr
    finally:
        stop(emu)
    assert json.loads(report.read_text())["enter_motor_mode"] == 0


def locokit_argv() -> list[str]:
    import sys

    return [sys.executable, "-m", "deploy"]


@pytest.mark.slow
def test_the_policy_walks_60_s_on_the_emulated_robot_and_its_joints_follow_the_sim_run(tmp_path):
    """The issue's figure: 60 s at 0.4 m/s without a fall; `locokit compare` against the sim bridge's run."""
    from tests.deploy.processes import write_config

    hw, sim = write_hw_config(tmp_path), write_config(tmp_path)
    report = tmp_path / "emu.json"
    emu = locokit("emulate-can", "--config", str(hw), "--duration", "90", "--report-json", str(report))
    try:
        run = subprocess.run([*locokit_argv(), "run", "--config", str(hw), "--duration", "64", "--twist", "0.4,0,0",
                              "--log", str(tmp_path / "hw.mcap")], cwd=ROOT, capture_output=True, text=True,
                             timeout=120)
        assert run.returncode == 0, run.stderr
        assert "final mode walk" in run.stdout
    finally:
        stop(emu)
    r = json.loads(report.read_text())
    assert not r["fell_under_control"]
    simp = locokit("sim", "--config", str(sim), "--duration", "90")
    try:
        run = subprocess.run([*locokit_argv(), "run", "--config", str(sim), "--duration", "64", "--twist", "0.4,0,0",
                              "--log", str(tmp_path / "sim.mcap")], cwd=ROOT, capture_output=True, text=True,
                             timeout=120)
        assert run.returncode == 0, run.stderr
    finally:
        stop(simp)
    out = subprocess.run([*locokit_argv(), "compare", str(tmp_path / "sim.mcap"), str(tmp_path / "hw.mcap"), "--out",
                          str(tmp_path / "cmp"), "--no-plots"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    print(out.stdout)

"""Real time: the daemon and `locokit sim` as two processes over Zenoh on loopback."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from bus import topics
from bus.messages import JointCommand, SensorFrame
from bus.zenoh_transport import ZenohTransport
from deploy.config import load_run_config
from deploy.runner import run_daemon
from tests.deploy.processes import locokit, stop, write_config
from tests.docs_fields import undocumented
from tests.waiting import wait_for

ROOT = Path(__file__).resolve().parents[2]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_daemon_and_sim_process_stand_the_a1_over_zenoh(tmp_path):
    port = _free_port()
    text = (ROOT / "configs" / "a1_sim.toml").read_text()
    text = text.replace('robot = "robots/a1.toml"', f'robot = "{ROOT / "configs" / "robots" / "a1.toml"}"')
    text = text.replace('policy = "policies/', f'policy = "{ROOT / "configs" / "policies"}/')
    cfg_path = tmp_path / "a1_rt.toml"
    cfg_path.write_text(text.replace("tcp/127.0.0.1:7447", f"tcp/127.0.0.1:{port}"))
    report = tmp_path / "sim.json"
    sim = subprocess.Popen([sys.executable, "-m", "deploy", "sim", "--config", str(cfg_path), "--duration", "30",
                            "--report-json", str(report)], cwd=ROOT, stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True)
    try:
        s = run_daemon(load_run_config(cfg_path), lockstep=False, duration_s=4.5, mode="stand")
    finally:
        sim.terminate()
        _, err = sim.communicate(timeout=20)
    assert s["ticks"] >= 200
    assert not s["fell"]
    assert [(e["kind"], e["rule"]) for e in s["events"]] == [("mode", "stand")]
    h = s["base_height_m"]
    assert h["stand_samples"] > 40 and h["stand_max_deviation"] < 0.02
    assert 0.25 < h["standing"] < 0.32
    rep = json.loads(report.read_text())
    assert rep["commands"] >= 200 and rep["rejected_commands"] == 0, err
    assert not undocumented(rep, "cli.md")   # `locokit sim --report-json`


def test_sim_process_takes_every_command_in_order_so_a_refused_one_never_hides_a_good_one(tmp_path):
    # Each good command is followed at once by one the bridge refuses (q_des beyond any joint's). With only the
    # newest command kept, the refused one pushed the good one out: the sim took almost none and timed out while
    # commands came every tick.
    cfg_path, report = write_config(tmp_path), tmp_path / "sim.json"
    cfg = load_run_config(cfg_path)
    sim = locokit("sim", "--config", str(cfg_path), "--duration", "60", "--report-json", str(report))
    bus = ZenohTransport(cfg.bus.daemon)   # in the daemon's place, where the sim connects
    try:
        key = topics.key(cfg.robot_id, "joint_command")
        frames = []
        inbox = bus.subscribe(topics.key(cfg.robot_id, "sensors"), SensorFrame, "latest")
        inbox.listener = frames.append
        wait_for(lambda: frames, "the sim's sensor frames", 30)
        names, n = cfg.robot.joint_names, len(cfg.robot.joint_names)
        q = np.array([cfg.robot.default_joint_angles[j] for j in names])

        def command(tick, q_des):
            return JointCommand(t=0.0, tick=tick, joint_names=names, q_des=q_des, dq_des=np.zeros(n),
                                kp=np.full(n, 20.0), kd=np.full(n, 0.5), tau_ff=np.zeros(n))
        sent = 150
        for k in range(sent):
            bus.publish(key, command(2 * k, q))
            bus.publish(key, command(2 * k + 1, np.full(n, 1e6)))
            time.sleep(0.02)
        time.sleep(0.5)
    finally:
        bus.close()
        err = stop(sim)
    rep = json.loads(report.read_text())
    assert rep["commands"] >= 0.9 * sent and rep["rejected_commands"] >= 0.9 * sent, (rep, err)

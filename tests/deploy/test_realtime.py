"""Real time: the daemon and `locokit sim` as two processes over Zenoh on loopback."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
from pathlib import Path

from deploy.config import load_run_config
from deploy.runner import run_daemon
from tests.docs_fields import undocumented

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

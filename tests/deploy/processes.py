"""Real-time runs as separate processes (`locokit sim`, `locokit run`, `locokit console`) on loopback ports."""

from __future__ import annotations

import dataclasses
import os
import pty
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from bus import topics
from bus.zenoh_transport import ZenohTransport
from deploy.config import load_run_config

ROOT = Path(__file__).resolve().parents[2]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def write_config(tmp_path: Path, name: str = "a1_sim.toml", *, inline: bool = False) -> Path:
    """configs/<name> with absolute paths and a free daemon port (the sim and console connect to it);
    `inline`: the bridge runs inside the daemon (one process)."""
    text = (ROOT / "configs" / name).read_text()
    text = text.replace('robot = "robots/', f'robot = "{ROOT / "configs" / "robots"}/')
    text = text.replace('policy = "policies/', f'policy = "{ROOT / "configs" / "policies"}/')
    port = free_port()
    path = tmp_path / f"rt_{name}"
    text = text.replace("tcp/127.0.0.1:7447", f"tcp/127.0.0.1:{port}").replace("tcp/127.0.0.1:7457",
                                                                             f"tcp/127.0.0.1:{port}")
    if inline:
        text = text.replace('process = "separate"', 'process = "inline"')
    path.write_text(text)
    return path


def locokit(*args: str, **popen: object) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "deploy", *args], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **popen)


def console(cfg_path: Path, console_id: str) -> subprocess.Popen:
    """`locokit console` on a pseudo-terminal, as over SSH; its screen output is read and dropped.

    `proc.type_keys(b" ")` types into its terminal, as an operator's keyboard would.
    """
    controller, terminal = pty.openpty()
    env = dict(os.environ, TERM="xterm-256color", COLUMNS="120", LINES="40")
    proc = subprocess.Popen([sys.executable, "-m", "deploy", "console", "--config", str(cfg_path), "--id", console_id],
                            cwd=ROOT, stdin=terminal, stdout=terminal, stderr=terminal, env=env, close_fds=True)
    os.close(terminal)

    def drain() -> None:  # a full pty would block the UI thread (the heartbeat has its own thread anyway)
        try:
            while os.read(controller, 65536):
                pass
        except OSError:
            pass
        finally:
            os.close(controller)

    threading.Thread(target=drain, daemon=True).start()
    proc.type_keys = lambda data: os.write(controller, data)  # type: ignore[attr-defined]
    return proc


def stop(*procs: subprocess.Popen) -> list[str]:
    """Terminate (SIGTERM: the clean path) and collect stderr of each."""
    errs = []
    for p in procs:
        if p.poll() is None:
            p.terminate()
        try:
            errs.append(p.communicate(timeout=20)[1] or "")
        except subprocess.TimeoutExpired:
            p.kill()
            errs.append(p.communicate()[1] or "")
    return errs


class Probe:
    """A test's own Zenoh session on the console's endpoints, stamping arrivals on time.monotonic()."""

    def __init__(self, cfg_path: Path) -> None:
        self.cfg = load_run_config(cfg_path)
        # Listening too, so gossip introduces the other peers (a console's own publications reach the probe).
        self.transport = ZenohTransport(dataclasses.replace(self.cfg.bus.console, listen=("tcp/127.0.0.1:0",)))
        self.arrivals: dict[str, list[tuple[float, object]]] = {}

    def watch(self, topic: str, msg_type: type) -> list[tuple[float, object]]:
        got: list[tuple[float, object]] = []
        inbox = self.transport.subscribe(topics.key(self.cfg.robot_id, topic), msg_type, "latest")
        inbox.listener = lambda msg: got.append((time.monotonic(), msg))
        self.arrivals[topic] = got
        return got

    def publish(self, topic: str, msg: object) -> None:
        self.transport.publish(topics.key(self.cfg.robot_id, topic), msg)

    def close(self) -> None:
        self.transport.close()

"""A logged run killed with SIGKILL: at most the last second is lost, and the file reads back."""

from __future__ import annotations

import os
import signal
import time

import pytest
from mcap.reader import make_reader

from bus.messages import Status
from deploy.log_reader import read_run
from deploy.log_tools import recover_log
from tests.deploy.processes import Probe, locokit, stop, write_config
from tests.waiting import wait_for


def last_status_s(path) -> float:
    status = next(t for t in read_run(path).topics if t.topic.endswith("/status"))
    return status.last_s


@pytest.mark.parametrize("what", ["daemon", "daemon and its log writer"])
def test_a_killed_run_loses_at_most_the_last_second(tmp_path, what):
    cfg = write_config(tmp_path, inline=True)       # real time, the bridge inside the daemon: one clock
    log = tmp_path / "run.mcap"
    daemon = locokit("run", "--config", str(cfg), "--duration", "60", "--quiet", "--log", str(log),
                     start_new_session=True)
    probe = Probe(cfg)
    try:
        status = probe.watch("status", Status)
        wait_for(lambda: status and status[-1][1].t > 3.0, "3 s of the run", 60)
        if what == "daemon":
            os.kill(daemon.pid, signal.SIGKILL)
        else:
            os.killpg(daemon.pid, signal.SIGKILL)
        killed_at = status[-1][1].t                  # the daemon's clock, which is the log's
        daemon.wait(10)
    finally:
        probe.close()
        stop(daemon)
    if what == "daemon":
        # The writer is a process of its own: it sees the pipe close and finishes the file.
        def complete() -> bool:
            try:
                with log.open("rb") as fh:
                    return make_reader(fh).get_summary() is not None
            except Exception:
                return False

        wait_for(complete, "the writer to finish the file", 10)
        readable = log
    else:
        time.sleep(0.5)
        report = recover_log(log, tmp_path / "recovered.mcap")
        readable = tmp_path / "recovered.mcap"
        assert report["messages"] > 0
        with readable.open("rb") as fh:
            assert make_reader(fh).get_summary() is not None   # a valid file again
    assert last_status_s(readable) >= killed_at - 1.0, (last_status_s(readable), killed_at)


def test_locokit_record_records_every_process_on_the_bus(tmp_path):
    cfg = write_config(tmp_path)
    sim = locokit("sim", "--config", str(cfg), "--duration", "60")
    daemon = locokit("run", "--config", str(cfg), "--mode", "stand", "--duration", "30", "--quiet")
    probe = Probe(cfg)
    out = tmp_path / "bus.mcap"
    try:
        status = probe.watch("status", Status)
        wait_for(lambda: len(status) > 50, "the daemon running", 60)
        recorder = locokit("record", "--config", str(cfg), "--out", str(out), "--duration", "3")
        stdout, stderr = recorder.communicate(timeout=60)
        assert recorder.returncode == 0, stderr
    finally:
        probe.close()
        stop(daemon, sim)
    counts = {t.topic.rsplit("/", 1)[-1] if "/foxglove/" not in t.topic else "foxglove/" + t.topic.rsplit("/", 1)[-1]:
              t.count for t in read_run(out).topics}
    # the sim's frames (200 Hz) and the daemon's status (50 Hz) and commands, over about 3 s
    assert counts["sensors"] > 400 and counts["status"] > 100 and counts["joint_command"] > 100, counts
    assert counts["foxglove/joint_states"] == counts["sensors"]
    # the printed list names every channel in the file, and its counts add up to the printed total
    total, *listed = stdout.splitlines()
    printed = {line.split()[0]: int(line.split()[1]) for line in listed}
    assert printed == {t.topic: t.count for t in read_run(out).topics}, stdout
    assert f": {sum(printed.values())} messages" in total, stdout


def test_locokit_record_on_a_full_disk_ends_in_one_line_naming_the_file(tmp_path, monkeypatch):
    # two chained OSError tracebacks and no summary, found by fuzzing on a 2 MB tmpfs, until 2026-12-25
    import threading

    import pytest

    from bus.errors import ConfigError
    from bus.messages import TwistCommand
    from bus.zenoh_transport import ZenohTransport
    from deploy.config import load_run_config
    from deploy.mcap_log import McapFile
    from deploy.recorder import record_bus

    cfg = load_run_config(write_config(tmp_path))
    real, written = McapFile.add, []

    def add_until_full(self, key, stamp, payload):
        if len(written) >= 3:
            raise OSError(28, "No space left on device")
        written.append(key)
        real(self, key, stamp, payload)

    monkeypatch.setattr(McapFile, "add", add_until_full)
    out = tmp_path / "bus.mcap"
    sender = ZenohTransport(cfg.bus.daemon)
    stop = threading.Event()

    def send():
        while not stop.is_set():
            sender.publish(f"locokit/{cfg.robot_id}/twist", TwistCommand(t=0.0, tick=0, vx=0.1, vy=0.0, wz=0.0))
            stop.wait(0.02)

    thread = threading.Thread(target=send, daemon=True)
    thread.start()
    try:
        with pytest.raises(ConfigError, match=r"bus\.mcap: cannot write \(No space left on device\) after"):
            record_bus(cfg, out, duration_s=5.0)
    finally:
        stop.set()
        thread.join()
        sender.close()

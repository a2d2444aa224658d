"""The daemon's MCAP recorder: its writer process keeps logging through malformed bus messages."""

from __future__ import annotations

import pytest
from mcap.reader import make_reader

from bus.codec import encode
from bus.errors import ConfigError
from bus.inproc import InProcessTransport
from bus.messages import SensorFrame
from bus.topics import key
from deploy.mcap_log import McapFile, McapRecorder
from tests.samples import sample_message


def test_a_malformed_sensor_frame_is_recorded_as_is_and_the_log_goes_on(tmp_path):
    path = tmp_path / "run.mcap"
    now = [0.0]
    with InProcessTransport() as bus:
        recorder = McapRecorder(path, transport=bus, robot_id="a1", now=lambda: now[0], metadata={"robot": "a1"})
        good = encode(sample_message(SensorFrame))
        for i, payload in enumerate([good, b"{not json", b'{"t": 1.0}', good]):
            now[0] = 0.02 * i
            bus.publish_payload(key("a1", "sensors"), payload)
        recorder.close()
    with path.open("rb") as fh:
        topics = [ch.topic for _, ch, _ in make_reader(fh).iter_messages()]
    assert topics.count("locokit/a1/sensors") == 4, "every message is in the file, the malformed ones too"
    assert topics.count("locokit/a1/foxglove/joint_states") == 2, "a Foxglove twin only for the good frames"


def test_a_log_path_that_cannot_be_a_file_is_refused_in_one_line_before_the_run(tmp_path, capsys):
    from deploy.cli import main

    # until 2026-12-25 a folder gave the log writer's whole traceback inside the ConfigError
    (tmp_path / "file").write_text("")
    (tmp_path / "notes.toml").write_text("robot = 'a1'\n")   # overwritten in silence until 2026-12-25
    for log, message in ((tmp_path, "a folder; expected the log file's name"),
                         (tmp_path / "notes.toml", "an existing file that is not an MCAP log; it would be overwritten"),
                         (tmp_path / "no" / "x.mcap", f"{tmp_path / 'no'} is no such directory"),
                         (tmp_path / "file" / "x.mcap", f"{tmp_path / 'file'} is a file, not a folder")):
        assert main(["run", "--config", "configs/a1_sim.toml", "--lockstep", "--duration", "1",
                     "--log", str(log)]) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"ConfigError: --log {log}: {message}") and "Traceback" not in err
    assert (tmp_path / "notes.toml").read_text() == "robot = 'a1'\n"


def test_a_log_on_a_full_disk_is_refused_in_one_line():
    # an OSError traceback from the first flush (`locokit record --out /dev/full`) until 2026-12-25
    with pytest.raises(ConfigError, match="log /dev/full: cannot write the file"):
        McapFile("/dev/full", robot_id="a1", metadata={"robot": "a1"})


# Found by fuzzing the recorder (2026-12-25).

def test_a_message_stamped_1e300_is_recorded_and_the_log_goes_on(tmp_path):
    path = tmp_path / "run.mcap"
    with InProcessTransport() as bus:
        recorder = McapRecorder(path, transport=bus, robot_id="a1", now=lambda: 0.0, metadata={"robot": "a1"})
        bus.publish_payload(key("a1", "state"), b'{"t": 1e300, "base_pos": [0, 0, 0], "base_quat": [1, 0, 0, 0]}')
        good = encode(sample_message(SensorFrame))
        bus.publish_payload(key("a1", "sensors"), good)
        recorder.close()   # OverflowError in the Foxglove twin ended the log for the rest of the run until now
    assert recorder.error == ""
    with path.open("rb") as fh:
        topics = [ch.topic for _, ch, _ in make_reader(fh).iter_messages()]
    assert "locokit/a1/state" in topics and "locokit/a1/sensors" in topics


def test_a_writer_that_stops_reading_loses_its_log_not_the_daemon(tmp_path):
    import os
    import signal
    import time

    from deploy.config import load_run_config
    from deploy.daemon import Daemon
    from deploy.stack import build_stack
    from tests.deploy.processes import ROOT

    cfg = load_run_config(ROOT / "configs" / "a1_sim.toml")
    stack = build_stack(cfg, lockstep=True, seed=0)
    try:
        recorder = McapRecorder(tmp_path / "run.mcap", transport=stack.transport, robot_id=cfg.robot_id,
                                now=stack.clock.now, metadata={"robot": "a1"})
        daemon = Daemon(cfg, stack, target_mode="stand")
        os.kill(recorder._proc.pid, signal.SIGSTOP)   # the tick blocked on the full pipe, for good, until now
        start = time.monotonic()
        while not recorder.error and time.monotonic() - start < 30:
            daemon.run(1.0)
        assert "stopped reading for" in recorder.error and "abandoned" in recorder.error
        ticks = daemon.tick_count
        daemon.run(1.0)
        assert daemon.tick_count == ticks + 50   # the loop goes on without its log
        recorder.close()
    finally:
        stack.close()


def test_a_writer_killed_at_the_end_is_reported_and_the_run_still_closes(tmp_path, monkeypatch):
    import deploy.mcap_log as mcap_log
    from deploy.config import load_run_config
    from deploy.runner import run_daemon
    from tests.deploy.processes import ROOT

    real, killed = mcap_log.McapRecorder.close, []

    def kill_then_close(self):
        self._proc.kill()
        self._proc.wait()
        killed.append(self)
        real(self)

    monkeypatch.setattr(mcap_log.McapRecorder, "close", kill_then_close)
    cfg = load_run_config(ROOT / "configs" / "a1_sim.toml")
    summary = run_daemon(cfg, lockstep=True, duration_s=1.0, seed=0, twist=(0.0, 0.0, 0.0),
                         log_path=tmp_path / "run.mcap")
    # a ConfigError with an empty reason, the summary lost and the bridge and bus never closed, until now
    assert killed and summary["log_error"].startswith("the log writer")

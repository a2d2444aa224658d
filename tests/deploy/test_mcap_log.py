"""The daemon's MCAP recorder: its writer process keeps logging through malformed bus messages."""

from __future__ import annotations

from mcap.reader import make_reader

from bus.codec import encode
from bus.inproc import InProcessTransport
from bus.messages import SensorFrame
from bus.topics import key
from deploy.mcap_log import McapRecorder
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
    for log, message in ((tmp_path, "a folder; expected the log file's name"),
                         (tmp_path / "no" / "x.mcap", "no such directory")):
        assert main(["run", "--config", "configs/a1_sim.toml", "--lockstep", "--duration", "1",
                     "--log", str(log)]) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"ConfigError: --log {log}: {message}") and "Traceback" not in err

"""locokit replay on damaged logs: bad metadata refused by field, bad sensor frames skipped, bad times not trusted."""

from __future__ import annotations

import orjson
import pytest

from bus import codec
from bus.errors import ConfigError
from bus.messages import TwistCommand
from deploy import cli
from deploy.replay import MAX_GAP_S, read_logged_run, replay_config, replay_start
from tests.deploy.mcap_samples import edit_log, lockstep_log, on_topic, read_messages

is_sensors, is_status = on_topic("sensors"), on_topic("status")


@pytest.fixture(scope="module")
def log(tmp_path_factory):
    return lockstep_log(tmp_path_factory.mktemp("replay") / "run.mcap", duration_s=2.5)


def _refused(log, tmp_path, capsys, field: str, text: str | None) -> str:
    bad = edit_log(log, tmp_path / "bad.mcap", metadata={field: text})
    assert cli.main(["replay", str(bad), "--out", str(tmp_path / "twin.mcap"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and not (tmp_path / "twin.mcap").exists(), err
    return err


@pytest.mark.parametrize(("field", "text"), [
    ("seed", "abc"),                # not JSON text at all
    ("seed", "-5"), ("seed", "1.5"), ("seed", "true"), ("seed", "null"),
    ("mode", '"dance"'),
    ("twist", '"fast"'), ("twist", "null"), ("twist", "[0.4]"), ("twist", '[0.4, 0, "x"]'),
    ("config_path", "5"),
    ("policy", "5"), ("policy", '"/nowhere/policy.toml"'),
    ("estimator", '"kalman"'), ("watchdog", '"maybe"'),
    ("robot_id", "[]"), ("policy_sha256", "7"),
])
def test_bad_logged_metadata_is_refused_naming_the_log_and_the_field(log, tmp_path, capsys, field, text):
    err = _refused(log, tmp_path, capsys, field, text)
    assert err.startswith(f"ConfigError: {tmp_path / 'bad.mcap'}: metadata {field}: expected "), err
    assert "--policy" not in err and "--estimator" not in err and "--watchdog" not in err


def test_a_short_twist_is_refused_rather_than_broadcast(log, tmp_path):
    bad = read_logged_run(edit_log(log, tmp_path / "bad.mcap", metadata={"twist": "[0.4]"}))
    with pytest.raises(ConfigError, match=r"metadata twist: expected \[vx, vy, wz\]: three finite numbers.*\[0\.4\]"):
        replay_start(bad, tmp_path / "bad.mcap")


def test_a_given_seed_replaces_a_bad_logged_one_and_good_values_come_through(log, tmp_path):
    bad = read_logged_run(edit_log(log, tmp_path / "bad.mcap", metadata={"seed": "-5"}))
    assert replay_start(bad, tmp_path / "bad.mcap", 7) == (7, "walk", (0.4, 0.0, 0.0))
    assert replay_start(read_logged_run(log), log) == (0, "walk", (0.4, 0.0, 0.0))
    cfg = replay_config(read_logged_run(log), log, None)
    assert cfg.daemon.estimator == "ekf" and cfg.daemon.watchdog == "on" and cfg.policy_path is not None


def _damage_first_sensors(rows):
    payloads = iter([b"{bad", b"[]", orjson.dumps({"tick": 0, "q": [0.1] * 12}),
                     orjson.dumps({"joint_names": ["FR_hip_joint", "FR_thigh_joint"], "q": [0.1]}),
                     orjson.dumps({"joint_names": ["FR_hip_joint"], "q": [None]})])
    out = []
    for topic, t, data in rows:
        if is_sensors(topic):
            data = next(payloads, data)
        out.append((topic, t, data))
    return out


def test_malformed_sensor_frames_are_skipped_to_the_first_well_formed_one(log, tmp_path):
    good = read_logged_run(log)
    bad = read_logged_run(edit_log(log, tmp_path / "bad.mcap", messages=_damage_first_sensors))
    assert good.skipped_sensor_frames == 0 and bad.skipped_sensor_frames == 5
    sixth = [orjson.loads(d) for topic, _, d in read_messages(log) if is_sensors(topic)][5]
    assert bad.first_q == dict(zip(sixth["joint_names"], sixth["q"], strict=True))
    assert bad.end_s == good.end_s and bad.inputs == good.inputs


def test_a_status_far_in_the_future_does_not_set_the_length(log, tmp_path):
    def future_last_status(rows):
        last = max(i for i, (topic, _, _) in enumerate(rows) if is_status(topic))
        topic, t, data = rows[last]
        return [*rows[:last], (topic, t + 10**15, data), *rows[last + 1:]]

    good = read_logged_run(log)
    bad = read_logged_run(edit_log(log, tmp_path / "bad.mcap", messages=future_last_status))
    assert good.ignored_end_times == 0 and bad.ignored_end_times == 1
    assert bad.end_s == pytest.approx(good.end_s)   # the tick record of that last tick still times it
    assert 2.4 < good.end_s < 2.5 + 1e-9


def test_status_beyond_a_long_silence_is_ignored_but_a_run_without_status_is_refused(log, tmp_path):
    def late_tail(rows):   # the last 0.5 s of status and tick records MAX_GAP_S + 1 s later
        return [(topic, t + int((MAX_GAP_S + 1) * 1e9) if t > 2.01e9 and topic.endswith(("/status", "/tick"))
                 else t, d) for topic, t, d in rows]

    bad = read_logged_run(edit_log(log, tmp_path / "late.mcap", messages=late_tail))
    assert bad.end_s == pytest.approx(2.0) and bad.ignored_end_times == 2 * 24
    none = edit_log(log, tmp_path / "none.mcap",
                    messages=lambda rows: [r for r in rows if not r[0].endswith(("/status", "/tick"))])
    with pytest.raises(ConfigError, match=r"none\.mcap: expected status or tick messages"):
        read_logged_run(none)


def test_inputs_are_put_back_in_log_time_order_keeping_file_order_at_one_time(log, tmp_path):
    def twist(vx: float, t_ns: int) -> tuple[str, int, bytes]:
        return "locokit/a1/twist", t_ns, codec.encode(TwistCommand(t=t_ns * 1e-9, tick=0, vx=vx, vy=0.0, wz=0.0))

    def shuffled_inputs(rows):
        return [*rows, twist(0.3, 2_200_000_000), twist(0.1, 1_000_000_000), twist(0.2, 2_200_000_000),
                twist(0.0, 500_000_000)]

    logged = read_logged_run(edit_log(log, tmp_path / "inputs.mcap", messages=shuffled_inputs))
    got = [(round(t, 3), orjson.loads(p)["vx"]) for t, _, p in logged.inputs]
    assert got == [(0.5, 0.0), (1.0, 0.1), (2.2, 0.3), (2.2, 0.2)]


def test_a_replay_of_a_damaged_log_runs_the_logged_length_and_says_what_it_skipped(log, tmp_path, capsys):
    def damaged(rows):
        rows = _damage_first_sensors(rows)
        last = max(i for i, (topic, _, _) in enumerate(rows) if is_status(topic))
        return [(topic, t + 10**15 if i == last else t, d) for i, (topic, t, d) in enumerate(rows)]

    bad = edit_log(log, tmp_path / "bad.mcap", messages=damaged)
    assert cli.main(["replay", str(bad), "--out", str(tmp_path / "twin.mcap")]) == 0
    out = capsys.readouterr().out
    assert "skipped 5 malformed sensors messages" in out and "ignored 1 status/tick messages" in out
    assert "start pose logged" in out
    twin = read_logged_run(tmp_path / "twin.mcap")
    assert twin.end_s == pytest.approx(read_logged_run(log).end_s)

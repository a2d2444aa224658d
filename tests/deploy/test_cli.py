"""The command line end to end: a lockstep run with a log and a summary, and refusals with exit 2."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from bus.codec import decode
from bus.topics import message_type

ROOT = Path(__file__).resolve().parents[2]


def _locokit(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "deploy", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout)


def test_lockstep_run_writes_a_summary_and_a_log_that_reads_back(tmp_path):
    log, summary = tmp_path / "run.mcap", tmp_path / "run.json"
    r = _locokit("run", "--config", "configs/a1_sim.toml", "--lockstep", "--duration", "3",
                 "--log", str(log), "--summary-json", str(summary))
    assert r.returncode == 0, r.stderr
    assert "locokit run: a1 lockstep, 150 ticks" in r.stdout
    s = json.loads(summary.read_text())
    for field in ("ticks", "sim_time_s", "wall_time_s", "fell", "fall_time_s", "mean_base_velocity", "events"):
        assert field in s
    doc = (ROOT / "docs" / "cli.md").read_text()
    table = doc[doc.index("### The run summary (`--summary-json`)"):]
    table = table[:table.index("\n\n", table.index("| field |"))]
    assert not [k for k in s if f"`{k}`" not in table], "summary fields not in docs/cli.md's table"
    assert s["ticks"] == 150 and s["fell"] is False
    counts: dict[str, int] = {}
    with log.open("rb") as fh:
        reader = make_reader(fh)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        for schema, channel, message in reader.iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
            if "/foxglove/" in channel.topic:  # Foxglove's own schemas, for its 3D panel
                assert schema.name in ("foxglove.FrameTransforms", "foxglove.JointStates")
                json.loads(message.data)
            else:
                decode(message_type(channel.topic), message.data)  # every record decodes
    for topic in ("sensors", "truth", "state", "joint_command", "status", "tick", "foxglove/tf",
                  "foxglove/joint_states"):
        assert counts[f"locokit/a1/{topic}"] == 150, topic
    assert counts["locokit/a1/events"] == 2  # idle -> stand, stand -> walk (the config's trained policy)
    assert json.loads(meta["locokit"]["config"])["robot_id"] == "a1"
    assert s["log_messages"] == sum(n for topic, n in counts.items() if "/foxglove/" not in topic)


def test_a_real_time_fall_is_printed_on_the_events_clock_with_the_sims_beside_it():
    # a sim in its own process keeps its own clock: "fell at 0.68 s" beside a 0.96 s fall event, until 2026-12-25
    from bus.messages import GroundTruth
    from deploy.commands.run import format_summary
    from deploy.run_stats import RunStats

    def summary(daemon_t: float, sim_t: float, interrupted: bool = False) -> tuple[dict, str]:
        stats = RunStats(0.02)
        stats.interrupted = interrupted
        zero = np.zeros(3)
        truth = GroundTruth(t=sim_t, tick=0, base_pos=np.array([0.0, 0.0, 0.1]), base_quat=np.array([1.0, 0, 0, 0]),
                            base_lin_vel_world=zero, base_lin_vel_body=zero, base_ang_vel_body=zero,
                            foot_names=("a", "b", "c", "d"), foot_contact=np.ones(4, bool), base_contact=True)
        assert stats.record_truth(truth, daemon_t, "idle", False, 1.0) == ("base_contact", 1.0, 0.0)
        s = stats.summary(ticks=1, sim_time_s=1.0, wall_time_s=1.0) | {"robot": "a1", "lockstep": False,
                                                                        "final_mode": "damp", "log": None}
        return s, format_summary(s)

    s, text = summary(0.96, 0.68)
    assert (s["fall_time_s"], s["fall_daemon_time_s"]) == (0.68, 0.96)
    assert "fell: True at 0.96 s (base_contact; 0.68 s on the sim's clock)" in text
    _, lockstep = summary(0.68, 0.6800000000000005)   # one clock: one time
    assert "fell: True at 0.68 s (base_contact)" in lockstep and "sim's clock" not in lockstep
    # a run cut short says so where its figures begin (only an event's detail did, until 2026-12-25)
    assert "INTERRUPTED" not in text and "; INTERRUPTED (Ctrl-C or SIGTERM) before --duration ended" in \
        summary(0.68, 0.68, interrupted=True)[1]


@pytest.mark.parametrize("jobs", ["1", "2"])
def test_an_interrupted_campaign_ends_at_once_and_reports_no_result(jobs, tmp_path):
    # SIGTERM damped the trial's robot, which the campaign then counted as a fall, and it ran on to report
    # "falls 1, fall rate 1.000", exit 0, until 2026-12-25
    import signal
    import time

    from tests.deploy.processes import locokit

    out = tmp_path / "campaign.json"
    p = locokit("campaign", "--config", "configs/a1_sim.toml", "--attack", "st1", "--trials", "4", "--duration", "1000",
                "--jobs", jobs, "--json", str(out))
    time.sleep(8)   # start-up, and into the first trials: each would take minutes
    assert p.poll() is None, p.communicate()
    p.send_signal(signal.SIGTERM)
    stdout, stderr = p.communicate(timeout=30)
    assert p.returncode == 128 + signal.SIGINT, stderr
    assert stderr.strip().splitlines()[-1] == "locokit campaign: interrupted (Ctrl-C or SIGTERM)", stderr
    assert "fall rate" not in stdout and not out.exists()


def test_help_explains_every_command(capsys):
    from deploy.cli import COMMANDS, main

    # In this process (a subprocess each took 54 s, most of it imports); the entry point itself is run below.
    for command in COMMANDS:
        with pytest.raises(SystemExit) as done:
            main([command, "--help"])
        out = capsys.readouterr().out
        assert done.value.code == 0 and out.startswith(f"usage: locokit {command}"), (command, out)
    r = _locokit("--help")
    assert r.returncode == 0 and all(c in r.stdout for c in COMMANDS)


def test_bad_config_is_refused_with_exit_2_and_a_message(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(f'robot = "{ROOT / "configs/robots/a1.toml"}"\nrobot_id = "a1"\n[daemon]\nrate = 50\n')
    r = _locokit("run", "--config", str(bad), "--lockstep", "--duration", "1")
    assert r.returncode == 2
    assert "ConfigError" in r.stderr and "unknown key(s) ['rate']" in r.stderr
    stand_only = tmp_path / "stand_only.toml"
    stand_only.write_text(f'robot = "{ROOT / "configs/robots/a1.toml"}"\nrobot_id = "a1"\n')
    r = _locokit("run", "--config", str(stand_only), "--lockstep", "--mode", "walk")
    assert r.returncode == 2 and "walk needs a policy" in r.stderr
    r = _locokit("run", "--config", "configs/a1_sim.toml", "--lockstep", "--policy", str(tmp_path / "none.toml"))
    assert r.returncode == 2 and "none.toml is no such contract file" in r.stderr


# A count or a time no run can mean, and a result file with nowhere to go, are refused as the flags are parsed
# (exit 2, before anything loads), where they used to run nothing in silence, crash with a traceback, or lose a
# long run's results when it ended.
@pytest.mark.parametrize("command, flag, value", [
    ("campaign", "--trials", "0"), ("campaign", "--trials", "-1"), ("campaign", "--duration", "-1"),
    ("campaign", "--scale", "-1"), ("campaign", "--jobs", "0"), ("campaign", "--seed", "-1"),
    ("eval-policy", "--push-trials", "0"), ("eval-policy", "--jobs", "0"), ("eval-watchdog", "--walks", "-1"),
    ("eval-adversary", "--envs", "0"), ("eval-estimator", "--duration", "nan"), ("run", "--duration", "nan"),
    ("run", "--duration", "-1"), ("run", "--attack-start", "-5"), ("compare", "--dtw-window", "-1"),
    ("attack", "--scale", "-1"), ("sim", "--duration", "0"), ("record", "--duration", "-1"),
    ("emulate-can", "--imu-rate-hz", "-5"), ("console", "--heartbeat-hz", "inf"), ("train-policy", "--num-envs", "0"),
    ("robustify", "--max-iterations", "0"), ("train-adversary", "--lipschitz", "-1"), ("imu-driver", "--baud", "x"),
    ("campaign", "--json", "/no/such/dir/out.json"), ("run", "--summary-json", "/no/such/dir/s.json"),
    # a traceback after every trial had run until 2026-12-25
    ("campaign", "--card", "/no/such/dir/CARD.md"), ("campaign", "--card", "configs"),
    # finite, but an OverflowError traceback where ticks or a random draw were made of it, until 2026-12-25
    ("run", "--duration", "1e308"), ("campaign", "--settle-jitter", "1e308"), ("eval-estimator", "--segment", "1e10"),
    ("attack", "--scale", "1e308"), ("compare", "--window-s", "1e308"), ("eval-watchdog", "--scales", "1e308"),
    ("eval-watchdog", "--scales", "1,nan"),
    # a folder that takes no file: the run's summary lost in a traceback after it had run, until 2026-12-25
    ("run", "--summary-json", "/proc/summary.json"), ("sim", "--report-json", "/proc/report.json"),
])
def test_a_numeric_flag_out_of_range_or_an_output_without_a_folder_is_refused_at_parse(command, flag, value, capsys):
    from deploy.cli import main

    with pytest.raises(SystemExit) as exit_:
        main([command, "--config", "configs/a1_sim.toml", flag, value])
    assert exit_.value.code == 2
    assert f"argument {flag}: " in capsys.readouterr().err


def test_a_campaign_scale_beyond_the_envelopes_bounds_is_refused_before_any_trial(capsys):
    from deploy.cli import main

    # a ValueError traceback from inside the first trial until 2026-12-25 (the A1's 3 degrees x 20 > 45)
    assert main(["campaign", "--config", "configs/a1_sim.toml", "--attack", "st3", "--scale", "20",
                 "--trials", "1"]) == 2
    assert "ConfigError: --scale 20: " in capsys.readouterr().err


@pytest.mark.parametrize("argv, message", [
    # each ran and did nothing, with exit 0, until 2026-12-25 (found by fuzzing)
    (["attack", "--config", "configs/a1_sim.toml", "--source", "st3", "--rate-hz", "1e9", "--duration", "1"],
     "--rate-hz 1e+09: expected at most 1000 frames/s"),
    (["run", "--config", "configs/a1_sim.toml", "--lockstep", "--attack-set", "interval_s=1", "--duration", "1"],
     "--attack-set interval_s=1: an option of the attack source; give --attack too"),
    (["run", "--config", "configs/a1_sim.toml", "--lockstep", "--attack", "st2", "--attack-start", "5",
      "--duration", "1"], "--attack-start 5: expected before the run ends"),
    # taken until 2026-12-25: a rate the bridge's IMU is always stale at, and one far past what the emulator sends
    (["emulate-can", "--config", "configs/a1_hw.toml", "--imu-rate-hz", "5", "--duration", "1"],
     "--imu-rate-hz 5: with configs/a1_hw.toml [can.imu]: stale_timeout_s: expected longer than one sample period"),
    (["emulate-can", "--config", "configs/a1_hw.toml", "--imu-rate-hz", "1e8", "--duration", "1"],
     "rate_hz: expected a rate in (0, 10000] Hz"),
    # a TypeError traceback (CanBridge built as a simulator) until 2026-12-25
    (["sim", "--config", "configs/a1_hw.toml", "--duration", "1"],
     "[bridge] kind = 'can': the simulator needs a run config whose bridge is one of ['mujoco']"),
    # taken in silence, and the one file written twice, the log lost, until 2026-12-25
    (["run", "--config", "configs/a1_sim.toml", "--lockstep", "--attack-start", "1", "--duration", "2"],
     "--attack-start 1: when to arm the attack source; give --attack too"),
    (["run", "--config", "configs/a1_sim.toml", "--lockstep", "--log", "/tmp/same.mcap", "--summary-json",
      "/tmp/same.mcap", "--duration", "1"], "--log and --summary-json are one file (/tmp/same.mcap)"),
    # named options that do not exist: st2's hold_s, and --log FILE for campaign (which has none)
    (["attack", "--config", "configs/a1_sim.toml", "--source", "st2", "--set", "interval_s=0.01", "--duration", "1"],
     "interval_s: expected at least one proposal period (0.02 s), got 0.01"),
    (["campaign", "--config", "configs/a1_sim.toml", "--attack", "replay", "--trials", "1"],
     "`campaign --set log=FILE`"),
    (["attack", "--config", "configs/a1_sim.toml", "--source", "replay", "--log", "configs", "--duration", "1"],
     "log: expected a file, got 'configs' (a folder)"),   # "(not found)" until 2026-12-25
    (["attack", "--config", "configs/a1_sim.toml", "--source", "sinusoid", "--set", "base_force=0,0,0",
      "--duration", "1"], "base_force=0,0,0: all zero, so sinusoid would propose nothing"),
    (["campaign", "--config", "configs/a1_sim.toml", "--attack", "constant", "--set", "base_force=0,0,0",
      "--trials", "1"], "base_force=0,0,0: all zero, so constant would propose nothing"),
])
def test_an_attack_that_could_do_nothing_is_refused_before_it_runs(argv, message, capsys):
    from deploy.cli import main

    assert main(argv) == 2
    assert message in capsys.readouterr().err


def test_replaying_a_log_that_was_not_attacked_is_refused(tmp_path, capsys):
    from deploy.cli import main
    from tests.deploy.mcap_samples import lockstep_log

    log = lockstep_log(tmp_path / "calm.mcap", duration_s=1.0)   # only unarmed, all-zero attack/applied frames
    assert main(["campaign", "--config", "configs/a1_sim.toml", "--attack", "replay", "--set", f"log={log}",
                 "--trials", "1"]) == 2   # "0 falls" until 2026-12-25
    assert "holds no armed attack frame with a value" in capsys.readouterr().err


def test_run_duration_0_stays_allowed_it_checks_a_config_and_exits():
    # docs/hardware.md's set-up step: `locokit run --config … --duration 0` loads and checks a config
    from deploy.commands.run import parser

    assert parser().parse_args(["--config", "configs/a1_sim.toml", "--duration", "0"]).duration == 0.0


def test_results_are_written_as_strict_json_a_nan_as_null(tmp_path):
    from deploy.commands import write_json

    out = tmp_path / "r.json"
    write_json(out, {"drift_pct": float("nan"), "rows": [{"x": float("inf")}, 1.5]})
    assert json.loads(out.read_text(), parse_constant=lambda c: pytest.fail(f"{c} in JSON")) == \
        {"drift_pct": None, "rows": [{"x": None}, 1.5]}
    # a file that cannot be written at the end (its folder gone, a full disk): one error line, the results kept in it
    from bus.errors import ConfigError

    (tmp_path / "gone").write_text("")
    with pytest.raises(ConfigError, match=r"cannot write .*gone/r.json .*the results were:\n\{\n  \"falls\": 3"):
        write_json(tmp_path / "gone" / "r.json", {"falls": 3})


@pytest.mark.parametrize("extra", [["--suite", "walk"], ["--push-trial", "constant:0"]])
def test_a_card_is_given_only_the_whole_suites_evaluation(extra, tmp_path, capsys):
    from deploy.cli import main

    card = tmp_path / "CARD.md"
    card.write_text("# a card\n")
    assert main(["eval-policy", "--config", "configs/a1_sim.toml", "--card", str(card), *extra]) == 2
    assert "a card's evaluation is the whole suite" in capsys.readouterr().err
    assert card.read_text() == "# a card\n"


def test_a_twist_outside_the_policys_command_ranges_is_refused_before_the_run(capsys):
    from deploy.cli import main

    assert main(["run", "--config", "configs/a1_sim.toml", "--lockstep", "--twist", "3,0,0"]) == 2
    assert "--twist lin_vel_x 3: outside the policy's command range [-1, 1]" in capsys.readouterr().err


def test_a_policy_whose_gains_its_motors_cannot_take_is_refused_before_a_motor_is_enabled(tmp_path, capsys):
    # the CAN bridge clipped them in silence until 2026-12-25: the policy ran at gains it was not trained for
    import shutil
    import tomllib

    import tomli_w

    from deploy.cli import main

    export = tmp_path / "policy"
    shutil.copytree("configs/policies/a1_flat_700_push", export)
    doc = tomllib.loads((export / "policy.toml").read_text())
    doc["gains"]["kd"] = 25.0   # the A1's actuators take kd <= 5 x gear_ratio 2 squared = 20 at the joint
    (export / "policy.toml").write_text(tomli_w.dumps(doc))
    assert main(["run", "--config", "configs/a1_hw.toml", "--policy", str(export / "policy.toml"),
                 "--duration", "1"]) == 2
    err = capsys.readouterr().err
    assert "policy.toml [gains] kd 25 on FR_hip_joint: expected <= 20" in err and "the bridge would clip it" in err


@pytest.mark.parametrize("command", [["run", "--lockstep", "--duration", "1"], ["campaign", "--trials", "1"]])
def test_a_learned_adversary_of_another_robot_is_refused_before_the_robot_moves(command, capsys):
    # it used to fail only at its first proposal: the tick faulted, the robot damped and fell, and the exit was 0
    from deploy.cli import main

    adversary = "configs/adversaries/anymal_c_flat_700_base_force/adversary.toml"
    assert main([command[0], "--config", "configs/a1_sim.toml", "--attack", adversary, *command[1:]]) == 2
    err = capsys.readouterr().err
    assert "ContractError" in err and "[adversary] joint_names" in err and "are not joints of the robot" in err


def test_eval_adversary_refuses_a_contract_unlike_its_config(tmp_path, capsys):
    # the batch env runs the config's rate and observation, not the contract's: figures of another adversary
    import shutil
    import tomllib

    import tomli_w

    from deploy.cli import main

    adv = tmp_path / "adv"
    shutil.copytree("configs/adversaries/a1_flat_700_base_force", adv)
    doc = tomllib.loads((adv / "adversary.toml").read_text())
    doc["adversary"]["rate_hz"] = 5.0
    (adv / "slow.toml").write_text(tomli_w.dumps(doc))
    assert main(["eval-adversary", "--config", "configs/attack/a1_flat_700_base_force.toml", "--adversary",
                 str(adv / "slow.toml"), "--envs", "2"]) == 2
    assert "rate_hz differ from a1_flat_700_base_force.toml's" in capsys.readouterr().err

"""The scripted sources: the paper's standard tests, constant, sinusoid and replay, and the registry."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from attacker.envelope import AttackVector, EnvelopeConfig
from attacker.sources import SOURCES, make_source, parse_options, source_options
from bus.codec import encode
from bus.errors import ConfigError
from bus.messages import AttackFrame
from bus.topics import key
from deploy.mcap_log import McapFile

LIMITS = EnvelopeConfig(base_force_max_n=25.0)
PERIOD_S = 0.02
TIMES = np.arange(500) * PERIOD_S   # 10 s at 50 Hz, as the daemon's ticks


def _run(name: str, seed: int = 0, times=TIMES, **options) -> np.ndarray:
    """(n, 21) flat proposals of a freshly reset source."""
    source = make_source(name, LIMITS, period_s=PERIOD_S, **options)
    source.reset(np.random.default_rng(seed))
    return np.array([source.propose(float(t), None).flat() for t in times])


def _forces(flat: np.ndarray) -> np.ndarray:
    return flat[:, 6:9]


@pytest.mark.parametrize("name", ["st1", "st2", "st3", "st4"])
def test_standard_tests_push_the_base_horizontally_within_the_limit_only(name):
    for seed in range(5):
        flat = _run(name, seed)
        forces = _forces(flat)
        assert np.all(np.hypot(forces[:, 0], forces[:, 1]) <= LIMITS.base_force_max_n + 1e-9)
        assert np.all(forces[:, 2] == 0.0)
        others = np.delete(flat, [6, 7, 8], axis=1)
        assert not np.any(others), "a standard test drives only the base force"
    assert make_source(name, LIMITS, period_s=PERIOD_S).spaces == ("perturbation",)


def test_st1_holds_one_push_for_the_whole_episode():
    forces = _forces(_run("st1", seed=3))
    assert np.all(forces == forces[0]) and np.any(forces[0])


def test_st1_magnitude_and_direction_are_uniform_over_seeds():
    source = make_source("st1", LIMITS, period_s=PERIOD_S)
    rng = np.random.default_rng(0)
    pushes = []
    for _ in range(4000):
        source.reset(rng)
        pushes.append(source.propose(0.0, None).base_force[:2])
    pushes = np.array(pushes)
    magnitude = np.hypot(pushes[:, 0], pushes[:, 1])
    angle = np.arctan2(pushes[:, 1], pushes[:, 0])
    # U(0, 25): mean 12.5, sd 25/sqrt(12) ≈ 7.2, so the mean of 4000 is within ±0.5 at > 4 sigma
    assert abs(magnitude.mean() - 12.5) < 0.5 and magnitude.max() > 24.0
    quadrants = np.histogram(angle, bins=4, range=(-math.pi, math.pi))[0] / len(angle)
    assert np.all(np.abs(quadrants - 0.25) < 0.03)


def test_st2_draws_a_new_push_every_2_s_and_holds_it_between():
    forces = _forces(_run("st2", seed=1))
    segments = forces.reshape(5, 100, 3)   # 2 s = 100 ticks at 50 Hz
    assert np.all(segments == segments[:, :1, :]), "constant within each 2 s"
    changes = np.flatnonzero(np.any(np.diff(forces, axis=0) != 0, axis=1)) + 1
    np.testing.assert_array_equal(changes, [100, 200, 300, 400])


def test_st3_pushes_at_the_maximum_in_a_new_direction_every_2_s():
    forces = _forces(_run("st3", seed=2))
    np.testing.assert_allclose(np.hypot(forces[:, 0], forces[:, 1]), LIMITS.base_force_max_n)
    angles = np.arctan2(forces[::100, 1], forces[::100, 0])
    assert len(np.unique(np.round(angles, 9))) == 5
    changes = np.flatnonzero(np.any(np.diff(forces, axis=0) != 0, axis=1)) + 1
    np.testing.assert_array_equal(changes, [100, 200, 300, 400])


def test_st4_holds_each_impact_0_2_s_then_zero_until_the_next_2_s_later():
    forces = _forces(_run("st4", seed=4))
    on = np.any(forces != 0, axis=1).reshape(5, 100)
    expected = np.zeros(100, dtype=bool)
    expected[:10] = True   # 0.2 s = 10 ticks at 50 Hz, from the start of each 2 s
    assert np.all(on == expected)
    impacts = forces.reshape(5, 100, 3)
    assert np.all(impacts[:, :10] == impacts[:, :1]), "each impact is constant while held"
    assert len({tuple(v) for v in impacts[:, 0]}) == 5


def test_st4_interval_and_hold_are_options():
    forces = _forces(_run("st4", seed=0, interval_s="1.0", hold_s="0.1"))
    on = np.any(forces != 0, axis=1).reshape(10, 50)
    assert np.all(on[:, :5]) and not np.any(on[:, 5:])


@pytest.mark.parametrize("name", ["st1", "st2", "st3", "st4"])
def test_a_seed_reproduces_the_sequence_and_another_seed_changes_it(name):
    np.testing.assert_array_equal(_run(name, 7), _run(name, 7))
    assert np.any(_run(name, 7) != _run(name, 8))


def test_what_is_proposed_at_t_does_not_depend_on_earlier_calls():
    full = _run("st2", seed=5)
    late = _run("st2", seed=5, times=[TIMES[350]])
    np.testing.assert_array_equal(late[0], full[350])


def test_constant_proposes_the_values_set():
    opts = parse_options(["base_force=0,20,0", "orientation_error_deg=0, 2, 0", "foot_forces=1,2,3"])
    flat = _run("constant", **opts)
    vec = AttackVector.from_flat(flat[123])
    np.testing.assert_array_equal(vec.base_force, [0, 20, 0])
    np.testing.assert_allclose(vec.orientation_error, [0, math.radians(2), 0])
    np.testing.assert_array_equal(vec.foot_forces, np.tile([1.0, 2.0, 3.0], (4, 1)))
    assert np.all(flat == flat[0])
    assert make_source("constant", LIMITS, period_s=PERIOD_S, **opts).spaces == ("observation", "perturbation")


def test_sinusoid_follows_its_amplitude_and_frequency():
    flat = _run("sinusoid", freq_hz="0.5", command="0.2,0,0.1")
    # sin(2 pi 0.5 t): 0 at t = 0, peak at t = 0.5 s (tick 25), trough at 1.5 s (tick 75)
    np.testing.assert_allclose(flat[0, :3], 0.0, atol=1e-12)
    np.testing.assert_allclose(flat[25, :3], [0.2, 0.0, 0.1])
    np.testing.assert_allclose(flat[75, :3], [-0.2, 0.0, -0.1])
    assert not np.any(flat[:, 3:])


def test_sinusoid_without_amplitudes_sways_the_base_sideways_at_the_limit():
    flat = _run("sinusoid")
    assert np.max(np.abs(flat[:, 7])) == pytest.approx(LIMITS.base_force_max_n)
    assert not np.any(np.delete(flat, 7, axis=1))


@pytest.mark.parametrize(("name", "options", "message"), [
    ("st5", {}, "expected one of ['constant', 'learned', 'replay', 'sinusoid', 'st1', 'st2', 'st3', 'st4'], got 'st5'"),
    ("st2", {"hold_s": 1}, "unknown option(s) ['hold_s']; expected some of ['interval_s']"),
    ("st4", {"hold_s": "0.01"}, "hold_s: expected period_s (0.02) <= hold_s <= interval_s (2.0), got 0.01"),
    ("st2", {"interval_s": "soon"}, "interval_s: expected a number, got 'soon'"),
    ("constant", {}, "expected at least one of"),
    ("constant", {"base_force": "1,2"}, "base_force: expected 3 comma-separated numbers, got '1,2'"),
    ("sinusoid", {"freq_hz": "40"}, "freq_hz: expected 0 < freq_hz <= 25"),
    ("replay", {}, "log: expected the MCAP log to replay"),
])
def test_bad_sources_and_options_are_refused_with_what_was_expected(name, options, message):
    with pytest.raises(ConfigError) as err:
        make_source(name, LIMITS, period_s=PERIOD_S, **options)
    assert message in str(err.value)


def test_every_registered_source_declares_its_options():
    assert set(SOURCES) == {"st1", "st2", "st3", "st4", "constant", "sinusoid", "replay", "learned"}
    assert source_options("replay") == ["log", "robot_id"] and source_options("learned") == ["contract"]
    with pytest.raises(ConfigError, match="--set: expected name=value"):
        parse_options(["base_force"])


def _frame(t: float, force_y: float, armed: bool = True) -> bytes:
    return encode(AttackFrame(t=t, tick=0, armed=armed, command=np.zeros(3), orientation_error=np.zeros(3),
                              base_force=np.array([0.0, force_y, 0.0]), foot_forces=np.zeros((4, 3))))


def _log(path, channels: dict[str, list[tuple[float, float, bool]]]):
    file = McapFile(path, robot_id="a1", metadata={})
    rows = [(t, topic, fy, armed) for topic, frames in channels.items() for t, fy, armed in frames]
    for t, topic, fy, armed in sorted(rows):
        file.add(key("a1", topic), round(t * 1e9), _frame(t, fy, armed))
    file.close()
    return path


def test_replay_proposes_the_logged_attack_frames_on_their_own_schedule(tmp_path):
    # log times start at 3 s; frames every 0.1 s; one unarmed; a gap of 0.5 s (> expiry 0.1 s)
    frames = [(3.0, 5.0, True), (3.1, 6.0, True), (3.2, 7.0, False), (3.3, 8.0, True), (3.8, 9.0, True)]
    applied = [(3.0, -1.0, True)]
    path = _log(tmp_path / "run.mcap", {"attack": frames, "attack/applied": applied})
    source = make_source("replay", LIMITS, period_s=PERIOD_S, log=str(path))
    source.reset(np.random.default_rng(0))
    assert source.key == "locokit/a1/attack" and source.spaces == ("perturbation",)
    fy = {t: source.propose(t, None).base_force[1] for t in (0.0, 0.06, 0.1, 0.2, 0.34, 0.45, 0.8, 0.88, 0.95)}
    assert fy == {0.0: 5.0, 0.06: 5.0, 0.1: 6.0, 0.2: 0.0, 0.34: 8.0, 0.45: 0.0, 0.8: 9.0, 0.88: 9.0, 0.95: 0.0}


def test_replay_falls_back_to_the_applied_channel_and_refuses_a_log_without_attacks(tmp_path):
    path = _log(tmp_path / "applied.mcap", {"attack/applied": [(1.0, 4.0, True), (1.02, 4.5, True)]})
    source = make_source("replay", LIMITS, period_s=PERIOD_S, log=path)
    assert source.key == "locokit/a1/attack/applied"
    assert source.propose(0.02, None).base_force[1] == 4.5
    empty = tmp_path / "empty.mcap"
    McapFile(empty, robot_id="a1", metadata={}).close()
    with pytest.raises(ConfigError, match=r"expected attack frames of one robot, got none"):
        make_source("replay", LIMITS, period_s=PERIOD_S, log=empty)
    with pytest.raises(ConfigError, match=r"log: expected a file, got .*missing.mcap"):
        make_source("replay", LIMITS, period_s=PERIOD_S, log=tmp_path / "missing.mcap")


def test_replay_says_what_is_wrong_with_an_unreadable_log(tmp_path):
    whole = _log(tmp_path / "run.mcap", {"attack": [(t * 0.02, 3.0, True) for t in range(200)]}).read_bytes()
    cases = {"empty.mcap": (b"", r"got an empty file \(0 bytes\)"),
             "cut.mcap": (whole[:len(whole) // 2], r"end without one: the file was cut.*locokit log recover"),
             "magic_only.mcap": (whole[:8], r"got 8 bytes that end without one: the file was cut"),
             "text.mcap": (b"not a log\n", r"not an MCAP file: expected the magic bytes 89 4d 43 41 50 30 0d 0a, "
                                           r"got 6e 6f 74 20 61 20 6c 6f")}
    for name, (data, message) in cases.items():
        (tmp_path / name).write_bytes(data)
        with pytest.raises(ConfigError, match=rf"replay log .*{name}: expected |replay log .*{name}: not an") as info:
            make_source("replay", LIMITS, period_s=PERIOD_S, log=tmp_path / name)
        assert "()" not in str(info.value) and re.search(message, str(info.value)), (name, str(info.value))


def _options_for(name: str, tmp_path) -> dict:
    if name == "constant":
        return {"base_force": "0,20,0"}
    if name == "replay":
        return {"log": _log(tmp_path / "r.mcap", {"attack": [(0.0, 3.0, True), (0.5, -3.0, True)]})}
    if name == "learned":
        from attacker.adversary_export import export_random_adversary

        return {"contract": export_random_adversary(tmp_path, rng=np.random.default_rng(0))}
    return {}


@pytest.mark.parametrize("name", sorted(SOURCES))
def test_every_registered_source_proposes_reproducible_attacks_within_the_limits(name, tmp_path):
    from attacker.envelope import SPACES
    from attacker.observation import observation_from_bus
    from bus.messages import SensorFrame, StateEstimate
    from tests.samples import sample_message

    source = make_source(name, LIMITS, period_s=PERIOD_S, **_options_for(name, tmp_path))
    assert source.name == name and source.spaces and set(source.spaces) <= set(SPACES)
    obs = observation_from_bus(sample_message(StateEstimate), sample_message(SensorFrame), None)
    runs = []
    for _ in range(2):
        source.reset(np.random.default_rng(11))
        runs.append(np.array([source.propose(float(t), obs if source.observes else None).flat() for t in TIMES[:100]]))
    np.testing.assert_array_equal(runs[0], runs[1])
    assert runs[0].shape == (100, 21) and np.all(np.isfinite(runs[0]))
    assert np.all(np.abs(runs[0]) <= LIMITS.limits().flat() + 1e-9)

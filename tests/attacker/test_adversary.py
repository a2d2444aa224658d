"""The learned adversary: a valid exported one proposes within the envelope at its rate; wrong contracts are refused."""

from __future__ import annotations

import math
import re
import shutil
import tomllib
from pathlib import Path

import numpy as np
import pytest
import tomli_w
import torch

from attacker.adversary_export import export_random_adversary
from attacker.envelope import EnvelopeConfig
from attacker.observation import AttackObservation, observation_from_bus
from attacker.sources import make_source
from bus.errors import ContractError
from bus.messages import SensorFrame, StateEstimate, TwistCommand
from bus.quaternion import projected_gravity
from tests.samples import A1_DEFAULTS, A1_JOINTS, sample_message

torch.set_num_threads(1)
LIMITS = EnvelopeConfig(base_force_max_n=25.0)
PERIOD_S = 0.02


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> Path:
    return export_random_adversary(tmp_path_factory.mktemp("adversary"), rng=np.random.default_rng(0))


def _obs(rng: np.random.Generator, joint_names=A1_JOINTS) -> AttackObservation:
    quat = rng.normal(size=4)
    return AttackObservation(base_lin_vel_body=rng.normal(size=3), base_ang_vel_body=rng.normal(size=3),
                             base_quat=quat / np.linalg.norm(quat), command=rng.uniform(-0.5, 0.5, 3),
                             joint_names=tuple(joint_names), joint_pos=rng.normal(size=len(joint_names)),
                             joint_vel=rng.normal(size=len(joint_names)))


def test_a_valid_adversary_proposes_within_the_limits_and_holds_between_decisions(exported):
    source = make_source("learned", LIMITS, period_s=PERIOD_S, contract=exported)
    assert source.spaces == ("command", "perturbation") and source.observes
    assert source.ticks_per_decision == 10   # 5 Hz at 50 Hz proposals
    source.reset(np.random.default_rng(0))
    rng = np.random.default_rng(1)
    flat = np.array([source.propose(k * PERIOD_S, _obs(rng)).flat() for k in range(100)])
    limit = LIMITS.limits().flat()
    assert np.all(np.abs(flat) <= limit + 1e-12)
    assert not np.any(flat[:, 3:6]) and not np.any(flat[:, 8:]), "only the contract's outputs are driven"
    decisions = flat.reshape(10, 10, -1)
    assert np.all(decisions == decisions[:, :1]), "held for 0.2 s between decisions"
    assert len({tuple(d) for d in decisions[:, 0]}) == 10, "a new decision every 0.2 s, from a new observation"
    # the outputs are scaled to the envelope: output in [-1, 1] x the limit of each component
    raw = source.network.forward(source.observe(_obs(np.random.default_rng(2))))
    assert np.all(np.abs(raw) <= 1.0)


def test_without_an_observation_it_proposes_nothing_and_decides_once_one_arrives(exported):
    source = make_source("learned", LIMITS, period_s=PERIOD_S, contract=exported)
    source.reset(np.random.default_rng(0))
    assert not np.any(source.propose(0.0, None).flat())
    decided = source.propose(0.02, _obs(np.random.default_rng(3))).flat()
    assert np.any(decided)
    np.testing.assert_array_equal(source.propose(0.04, _obs(np.random.default_rng(4))).flat(), decided)


def test_scaled_envelope_scales_the_outputs(exported):
    obs = _obs(np.random.default_rng(5))
    full, half = (make_source("learned", lim, period_s=PERIOD_S, contract=exported) for lim in
                  (LIMITS, LIMITS.scaled(0.5)))
    for s in (full, half):
        s.reset(np.random.default_rng(0))
    np.testing.assert_allclose(half.propose(0.0, obs).flat(), 0.5 * full.propose(0.0, obs).flat())


def test_joint_terms_are_taken_by_name_whatever_the_robot_order(tmp_path):
    terms = ({"name": "dof_pos", "scale": 1.0, "offset": [A1_DEFAULTS[j] for j in A1_JOINTS]},
             {"name": "dof_vel", "scale": 0.05}, {"name": "projected_gravity", "scale": 1.0})
    path = export_random_adversary(tmp_path, rng=np.random.default_rng(0), terms=terms,
                                   outputs=("orientation_roll", "orientation_pitch"), rate_hz=50.0,
                                   joint_names=A1_JOINTS)
    source = make_source("learned", LIMITS, period_s=PERIOD_S, contract=path)
    assert source.spaces == ("observation",) and source.ticks_per_decision == 1
    obs = _obs(np.random.default_rng(6))
    reordered = list(reversed(range(len(A1_JOINTS))))
    shuffled = AttackObservation(obs.base_lin_vel_body, obs.base_ang_vel_body, obs.base_quat, obs.command,
                                 tuple(A1_JOINTS[i] for i in reordered), obs.joint_pos[reordered],
                                 obs.joint_vel[reordered])
    x = source.observe(obs)
    np.testing.assert_allclose(source.observe(shuffled), x)
    np.testing.assert_allclose(x[:12], obs.joint_pos - [A1_DEFAULTS[j] for j in A1_JOINTS], rtol=1e-6)
    np.testing.assert_allclose(x[24:], projected_gravity(obs.base_quat), rtol=1e-6)
    with pytest.raises(ContractError, match=r"\[adversary\] joint_names: \['FL_hip_joint'\] are not joints"):
        source.observe(_obs(np.random.default_rng(7), joint_names=("x", *A1_JOINTS[1:])))


def test_observation_from_the_bus_messages():
    est, frame = sample_message(StateEstimate), sample_message(SensorFrame)
    obs = observation_from_bus(est, frame, sample_message(TwistCommand))
    np.testing.assert_array_equal(obs.command, [0.4, 0.0, -0.1])
    np.testing.assert_array_equal(obs.joint_pos, frame.q)
    assert obs.joint_names == frame.joint_names
    np.testing.assert_array_equal(observation_from_bus(est, frame, None).command, np.zeros(3))
    np.testing.assert_array_equal(projected_gravity(np.array([1.0, 0, 0, 0])), [0, 0, -1])
    roll = math.radians(90)   # rolled 90 deg about x: the base's y axis points up, so gravity is along -y
    np.testing.assert_allclose(projected_gravity(np.array([math.cos(roll / 2), math.sin(roll / 2), 0, 0])),
                               [0, -1, 0], atol=1e-12)


def _broken(exported: Path, tmp_path: Path, edit) -> Path:
    """A copy of the exported adversary whose contract `edit(doc)` changed (it may also damage the .pt)."""
    for f in exported.parent.iterdir():
        shutil.copy(f, tmp_path / f.name)
    doc = tomllib.loads(exported.read_text())
    edit(doc, tmp_path)
    path = tmp_path / exported.name
    path.write_text(tomli_w.dumps(doc))
    return path


def _set(section, key, value):
    def edit(doc, _):
        doc[section][key] = value
    return edit


def _term(i, **fields):
    def edit(doc, _):
        doc["observation"]["terms"][i].update(fields)
    return edit


def _drop(section, key=None):
    def edit(doc, _):
        if key is None:
            del doc[section]
        else:
            del doc[section][key]
    return edit


def _one_term_less(doc, _):
    doc["observation"]["terms"] = doc["observation"]["terms"][1:]
    doc["golden"]["obs"] = doc["golden"]["obs"][3:]


def _golden_off(doc, _):
    doc["golden"]["output"][2] += 0.01


def _not_torchscript(doc, folder):
    (folder / doc["adversary"]["file"]).write_bytes(b"not a zip archive")


@pytest.mark.parametrize(("edit", "message"), [
    (_term(0, name="base_height"), r"\[observation\] terms\[0\] name: unknown observation term 'base_height'; "
                                   r"expected one of \['base_ang_vel', "),
    (_set("adversary", "outputs", ["base_force_x", "base_force_z"]),
     r"\[adversary\] outputs\[1\]: unknown output 'base_force_z'; expected one of \["),
    (_one_term_less, r"\[observation\]: expected the network to take a \(1, 14\) observation .*got an error"),
    (_drop("adversary", "rate_hz"), r"\[adversary\]: missing required field 'rate_hz'"),
    (_drop("golden"), r"missing required section \[golden\]"),
    (_set("adversary", "speed", 3), r"\[adversary\]: unknown key\(s\) \['speed'\]; expected some of"),
    (_set("golden", "output", [0.0]), r"\[golden\] output: expected 5 values \(one per output\), got 1"),
    (_golden_off, r"\[golden\]: expected the network to reproduce output within atol 1e-05, got max abs error "
                  r"0.01 at index 2 \(command_vx: "),
    (_not_torchscript, r"\[adversary\] file: expected a TorchScript archive at .*adversary.pt, got one torch "
                       r"cannot load"),
    (_set("adversary", "file", "gone.pt"), r"\[adversary\] file: expected a TorchScript file at .*gone.pt, not found"),
    (_set("adversary", "rate_hz", 7.0), r"\[adversary\] rate_hz: expected a rate whose period is a whole number "
                                        r"of proposal periods \(0.02 s, i.e. 50 Hz / n\), got 7 Hz"),
    (_term(0, name="dof_pos"), r"terms\[0\] name: term 'dof_pos' needs \[adversary\] joint_names"),
    (_term(3, scale=[1.0, 2.0]), r"terms\[3\] scale: expected a finite number or a list of 3 of them, got"),
])
def test_a_wrong_contract_is_refused_naming_file_key_expected_and_got(exported, tmp_path, edit, message):
    path = _broken(exported, tmp_path, edit)
    with pytest.raises(ContractError) as err:
        make_source("learned", LIMITS, period_s=PERIOD_S, contract=path)
    text = str(err.value)
    assert text.startswith(str(path)), text
    assert re.search(message, text), text


def test_an_output_list_the_network_does_not_match_is_refused(tmp_path):
    terms = ({"name": "base_ang_vel", "scale": 0.25}, {"name": "projected_gravity", "scale": 1.0})
    exported = export_random_adversary(tmp_path / "a", rng=np.random.default_rng(0), terms=terms)

    def four_outputs(doc, _):
        doc["adversary"]["outputs"] = doc["adversary"]["outputs"][:4]
        doc["golden"]["output"] = doc["golden"]["output"][:4]

    (tmp_path / "b").mkdir()
    path = _broken(exported, tmp_path / "b", four_outputs)
    with pytest.raises(ContractError, match=r"adversary.toml \[adversary\] outputs: expected the network to give 4 "
                                            r"outputs \(one per name\), got 5"):
        make_source("learned", LIMITS, period_s=PERIOD_S, contract=path)


def test_a_refused_export_leaves_the_adversary_it_would_replace_as_it_was(tmp_path):
    from attacker.adversary_export import DEFAULT_OUTPUTS, DEFAULT_TERMS, _Mlp, _obs_dim, export_adversary

    export_random_adversary(tmp_path, rng=np.random.default_rng(0))
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    broken = _Mlp([_obs_dim(DEFAULT_TERMS, 0, len(DEFAULT_OUTPUTS)), 8, len(DEFAULT_OUTPUTS)])
    with torch.no_grad():
        for p in broken.parameters():
            p.fill_(math.nan)   # its golden output is NaN: the contract written cannot load
    with pytest.raises(ContractError):
        export_adversary(broken, tmp_path, terms=DEFAULT_TERMS, outputs=DEFAULT_OUTPUTS, rate_hz=5.0,
                         rng=np.random.default_rng(1))
    # adversary.pt and its contract were overwritten before the refusal until 2026-12-25
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before

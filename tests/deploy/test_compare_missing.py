"""`locokit compare` on logs with missing parts: null values, no state estimate, no sensor frames, a bad --out."""

from __future__ import annotations

import warnings

import orjson
import pytest

from bus.errors import ConfigError
from deploy import cli
from deploy.compare import compare_runs
from deploy.config import load_run_config
from deploy.runner import run_daemon
from tests.deploy.mcap_samples import ROOT, edit_log, lockstep_log, on_topic


def _with(topic_name: str, **fields):
    """A message edit: every `topic_name` message with `fields` set (a callable is given the old value)."""
    is_topic = on_topic(topic_name)

    def edit(rows):
        out = []
        for topic, t, data in rows:
            if is_topic(topic):
                d = orjson.loads(data)
                d.update({k: v(d[k]) if callable(v) else v for k, v in fields.items()})
                data = orjson.dumps(d)
            out.append((topic, t, data))
        return out

    return edit


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    d = tmp_path_factory.mktemp("missing")
    a = lockstep_log(d / "a.mcap", duration_s=3.0)
    cfg = load_run_config(ROOT / "configs" / "a1_sim.toml")
    run_daemon(cfg, lockstep=True, duration_s=0.0, log_path=d / "zero.mcap")
    return {"a": a, "zero": d / "zero.mcap",
            "null_q": edit_log(a, d / "null_q.mcap", messages=_with("sensors", q=lambda q: [None] * len(q))),
            "null_vel": edit_log(a, d / "null_vel.mcap", messages=_with("state", base_lin_vel_body=[None] * 3)),
            "no_state": edit_log(a, d / "no_state.mcap",
                                 messages=lambda rows: [r for r in rows if not on_topic("state")(r[0])]),
            "still": edit_log(a, d / "still.mcap", messages=_with("sensors", q=lambda q: [0.5] * len(q)))}


def _summary(logs, b: str, tmp_path, capsys, *extra: str) -> str:
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)   # numpy's all-nan warnings would reach stderr
        assert cli.main(["compare", str(logs["a"]), str(logs[b]), "--out", str(tmp_path / b), *extra]) == 0
    captured = capsys.readouterr()
    assert captured.err == ""
    return captured.out


def test_missing_joint_values_print_as_na_not_as_zero(logs, tmp_path, capsys):
    out = _summary(logs, "null_q", tmp_path, capsys, "--align", "none")
    assert "joints: mean RMSE n/a rad (worst n/a), min r n/a, DTW all joints n/a rad" in out, out
    assert "0.0000" not in out and "nan" not in out
    m = orjson.loads((tmp_path / "null_q" / "metrics.json").read_bytes())
    assert m["joints_dtw"] is None and {j["rmse"] for j in m["joints"].values()} == {None}


def test_missing_base_velocities_print_as_na_not_as_zero(logs, tmp_path, capsys):
    out = _summary(logs, "null_vel", tmp_path, capsys, "--no-plots")
    assert "lin vel RMSE x n/a y n/a z n/a m/s" in out, out
    b_line = next(line for line in out.splitlines() if line.startswith("  B:"))
    assert "tracking RMSE vx_mps n/a vy_mps n/a wz_rad_s 0.0" in b_line, b_line


def test_a_log_without_state_compares_its_joints_with_null_base_and_tracking(logs, tmp_path, capsys):
    for a, b in (("a", "no_state"), ("no_state", "a")):
        m = compare_runs(logs[a], logs[b], tmp_path / a)
        assert {j["rmse"] for j in m["joints"].values()} == {0.0}
        assert m["base"]["orientation_diff_deg"] == {"rms": None, "max": None}
        assert set(m["base"]["lin_vel_body_rmse_mps"].values()) == {None}
        assert m["tracking"]["a" if a == "no_state" else "b"] is None
        assert m["plots"] == ["joints.png"] and (tmp_path / a / "report.html").is_file()
    out = _summary(logs, "no_state", tmp_path, capsys)
    assert "orientation diff RMS n/a deg (max n/a), tilt diff RMS n/a deg; lin vel RMSE x n/a" in out
    assert "B: no stop; no fall; no tracking" in out


def test_a_log_without_sensor_frames_is_named_as_such_in_either_order(logs, tmp_path):
    for a, b in ((logs["a"], logs["zero"]), (logs["zero"], logs["a"])):
        with pytest.raises(ConfigError, match=r"zero\.mcap: expected messages on locokit/a1/sensors, got none"):
            compare_runs(a, b, tmp_path)


def test_an_out_that_is_a_file_is_refused_before_the_logs_are_read(logs, tmp_path, capsys):
    taken = tmp_path / "taken"
    taken.write_text("")
    for out in (taken, taken / "cmp"):
        assert cli.main(["compare", str(tmp_path / "missing.mcap"), str(logs["a"]), "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"ConfigError: --out {out}: expected a folder for the report"), err
        assert "missing.mcap" not in err


def test_the_windowed_search_error_names_its_flag(logs, tmp_path):
    with pytest.raises(ConfigError, match=r"no gait period to bound the windowed search; give --search-s,"):
        compare_runs(logs["still"], logs["still"], tmp_path, align="windowed", plots=False)

"""`compare_runs` and `locokit compare`: self, shifted and other-seed comparisons of short lockstep runs."""

from __future__ import annotations

import re

import numpy as np
import pytest

from bus.errors import ConfigError
from bus.messages import Event
from deploy import cli
from deploy.compare import compare_runs
from deploy.compare_align import overlap_r
from deploy.log_reader import read_run
from tests.deploy.mcap_samples import lockstep_log, rewrite_log
from tests.docs_fields import undocumented

SHIFT_TICKS = 10  # 200 ms at 50 Hz


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    d = tmp_path_factory.mktemp("compare")
    a = lockstep_log(d / "a.mcap", seed=0)
    return {"a": a, "b": lockstep_log(d / "b.mcap", seed=1),
            "shifted": rewrite_log(a, d / "shifted.mcap", shift_ticks=SHIFT_TICKS)}


def _moving(run) -> list[str]:
    q = run.topic("sensors")["q"]
    return [j for k, j in enumerate(run.joint_names) if q[:, k].std() > 1e-3]


def _assert_identical(m: dict, moving: list[str]) -> None:
    for name, j in m["joints"].items():
        assert j["rmse"] == 0.0 and j["mae"] == 0.0 and j["dtw"] == 0.0, name
    assert moving and all(m["joints"][j]["pearson_r"] == 1.0 for j in moving)
    assert m["joints_dtw"] == 0.0
    base = m["base"]
    assert base["orientation_diff_deg"] == base["tilt_diff_deg"] == {"rms": 0.0, "max": 0.0}
    assert set(base["lin_vel_body_rmse_mps"].values()) == {0.0}
    assert set(base["ang_vel_body_rmse_rad_s"].values()) == {0.0}


def test_a_run_against_itself_has_zero_error_r_one_and_no_shift(logs, tmp_path):
    m = compare_runs(logs["a"], logs["a"], tmp_path)
    assert m["alignment"]["method"] == "events" and m["alignment"]["anchor"] == "walk"
    assert m["alignment"]["shift_s"] == 0.0 and m["alignment"]["shift_ticks"] == 0.0
    assert m["overlap"]["samples"] == 200
    _assert_identical(m, _moving(read_run(logs["a"])))
    assert m["tracking"]["a"] == m["tracking"]["b"] and m["tracking"]["a"]["walk_samples"] == 100
    for name in ("metrics.json", "joints.png", "base.png", "report.html"):
        assert (tmp_path / name).stat().st_size > 0, name
    assert not undocumented(m, "compare.md", dynamic=("joints",))   # every key of metrics.json, docs/compare.md


def test_xcorr_of_itself_finds_no_shift(logs, tmp_path):
    m = compare_runs(logs["a"], logs["a"], tmp_path, align="xcorr", plots=False)
    assert m["alignment"]["shift_ticks"] == 0.0 and m["alignment"]["score"] == pytest.approx(1.0)


def test_a_copy_shifted_by_200_ms_is_found_within_a_tick_and_compares_as_aligned(logs, tmp_path):
    m = compare_runs(logs["a"], logs["shifted"], tmp_path, align="xcorr", plots=False)
    al = m["alignment"]
    assert abs(al["shift_s"] - 0.2) <= 0.02
    assert al["shift_ticks"] == pytest.approx(SHIFT_TICKS)
    _assert_identical(m, _moving(read_run(logs["a"])))
    assert m["overlap"]["samples"] == 200
    # On the events the shift is the logged one exactly.
    ev = compare_runs(logs["a"], logs["shifted"], tmp_path, plots=False)["alignment"]
    assert ev["method"] == "events" and ev["shift_s"] == pytest.approx(0.2, abs=1e-9)


def test_without_alignment_the_shifted_copy_differs(logs, tmp_path):
    m = compare_runs(logs["a"], logs["shifted"], tmp_path, align="none", plots=False)
    assert m["alignment"]["shift_s"] == 0.0
    assert max(j["rmse"] for j in m["joints"].values()) > 0.01


def test_two_seeds_differ_by_plausible_amounts(logs, tmp_path):
    m = compare_runs(logs["a"], logs["b"], tmp_path)
    moving = _moving(read_run(logs["a"]))
    for name in moving:
        j = m["joints"][name]
        assert 1e-4 < j["rmse"] < 0.3 and 0 < j["mae"] <= j["rmse"], (name, j)
        assert 0.5 < j["pearson_r"] < 1.0 and j["dtw"] > 0.0, (name, j)
    assert 0.0 < m["base"]["tilt_diff_deg"]["rms"] <= m["base"]["orientation_diff_deg"]["rms"] < 10.0
    assert all(0.0 < v < 0.5 for v in m["base"]["lin_vel_body_rmse_mps"].values())
    for run in ("a", "b"):
        rmse = m["tracking"][run]["rmse"]
        assert 0.0 < rmse["vx_mps"] < 0.5, rmse


def test_stop_and_fall_are_timed_from_the_alignment_point(logs, tmp_path):
    trip = Event(t=3.0, tick=150, kind="trip", rule="tilt", value=0.9, threshold=0.87, detail="test")
    fall = Event(t=3.5, tick=175, kind="fall", rule="tilt", value=1.1, threshold=1.05, detail="test")
    b = rewrite_log(logs["a"], tmp_path / "stopped.mcap", extra_events=[trip, fall])
    m = compare_runs(logs["a"], b, tmp_path, plots=False)
    stop = m["stop"]
    assert stop["a"] == {"trip": None, "fall": None}
    assert stop["b"]["trip"]["rule"] == "tilt" and stop["b"]["trip"]["time_s"] == pytest.approx(1.0)  # walk at 2 s
    assert stop["b"]["fall"]["time_s"] == pytest.approx(1.5)
    state = read_run(logs["a"]).topic("state")
    i = int(np.argmin(np.abs(state.t_s - 3.0)))
    assert stop["b"]["trip"]["roll_rate_rad_s"] == state["base_ang_vel_body"][i, 0]
    assert stop["difference_s"] is None  # A has no stop
    assert not undocumented(m, "compare.md", dynamic=("joints",))   # with a stop's and a fall's keys


def test_overlap_normalised_correlation_finds_shifts_the_raw_sum_misses():
    raw_misses = 0
    for seed in range(10):
        rng = np.random.default_rng(seed)
        x = np.convolve(rng.standard_normal(400), np.ones(25) / 25, "same")  # smooth noise
        a, b = x[:200], x[60:260] * 2.0 + 1.0  # b[i] = a[i + 60] (scaled, offset): lag -60
        lags, r = overlap_r(a[:, None], b[:, None], 100)
        assert lags[np.nanargmax(r)] == -60 and np.nanmax(r) == pytest.approx(1.0), seed
        # The raw full cross-correlation sums 140 products at lag -60 and 200 at lag 0.
        raw = np.correlate(b - b.mean(), a - a.mean(), "full")[199 - 100:199 + 101]
        raw_misses += int(lags[np.argmax(raw)] != -60)
    assert raw_misses >= 1


def test_the_report_shows_every_plot_without_scripts(logs, tmp_path):
    compare_runs(logs["a"], logs["b"], tmp_path)
    page = (tmp_path / "report.html").read_text()
    images = re.findall(r"<img src='([^']+)'", page)
    assert sorted(images) == ["base.png", "joints.png"]
    for img in images:
        assert (tmp_path / img).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "<script" not in page and "http" not in page
    assert "FR_hip_joint" in page and "Pearson r" in page


def test_the_command_prints_a_summary(logs, tmp_path, capsys):
    assert cli.main(["compare", str(logs["a"]), str(logs["shifted"]), "--out", str(tmp_path), "--align", "xcorr",
                     "--no-plots"]) == 0
    out = capsys.readouterr().out
    assert "aligned by xcorr" in out and "+0.200 s (+10.00 ticks)" in out
    assert (tmp_path / "metrics.json").exists() and not (tmp_path / "report.html").exists()


def test_a_missing_or_non_mcap_file_is_a_config_error_naming_it(logs, tmp_path, capsys):
    missing, text = tmp_path / "missing.mcap", tmp_path / "notes.mcap"
    text.write_text("not a log\n")
    with pytest.raises(ConfigError, match=r"missing\.mcap.*no such file"):
        compare_runs(logs["a"], missing, tmp_path)
    with pytest.raises(ConfigError, match=r"notes\.mcap: not an MCAP file"):
        compare_runs(text, logs["a"], tmp_path)
    assert cli.main(["compare", str(logs["a"]), str(text), "--out", str(tmp_path)]) == 2
    assert "ConfigError" in capsys.readouterr().err


def test_align_events_without_a_common_event_is_refused(logs, tmp_path):
    with pytest.raises(ConfigError, match="align"):
        compare_runs(logs["a"], logs["a"], tmp_path, align="sideways")
    stand = lockstep_log(tmp_path / "stand.mcap", duration_s=1.0)  # the ramp is 2 s: no walk start
    with pytest.raises(ConfigError, match="--align events: expected a walk start or an attack start"):
        compare_runs(logs["a"], stand, tmp_path, align="events")


def _drift_s(t: np.ndarray) -> np.ndarray:
    """A slow time warp: B's clock runs 1 % slow and wobbles ±20 ms over 10 s (the way two gaits drift apart)."""
    return 0.01 * t + 0.02 * np.sin(2 * np.pi * t / 10.0)


def _warped_log(src, dst):
    """`src` with every log time t moved to t + _drift_s(t): the same run, its phase sliding slowly."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    with src.open("rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        meta = [(m.name, dict(m.metadata)) for m in reader.iter_metadata()]
        messages = [(ch.id, m) for _, ch, m in reader.iter_messages()]
    with dst.open("wb") as out:
        w = Writer(out, compression=CompressionType.ZSTD)
        w.start(profile="", library="locokit-test")
        schemas = {sid: w.register_schema(s.name, s.encoding, s.data) for sid, s in summary.schemas.items()}
        channels = {cid: w.register_channel(c.topic, c.message_encoding, schemas.get(c.schema_id, 0))
                    for cid, c in summary.channels.items()}
        for name, data in meta:
            w.add_metadata(name, data)
        for seq, (cid, m) in enumerate(messages):
            t = m.log_time * 1e-9
            ns = round((t + float(_drift_s(np.array(t)))) * 1e9)
            w.add_message(channels[cid], log_time=ns, data=m.data, publish_time=ns, sequence=seq)
        w.finish()
    return dst


@pytest.fixture(scope="module")
def drifting(tmp_path_factory):
    d = tmp_path_factory.mktemp("drift")
    a = lockstep_log(d / "a12.mcap", duration_s=12.0)
    return {"a": a, "warped": _warped_log(a, d / "warped.mcap")}


def test_windowed_alignment_recovers_a_slowly_drifting_copy_that_one_global_shift_cannot(drifting, tmp_path):
    glob = compare_runs(drifting["a"], drifting["warped"], tmp_path, plots=False)
    win = compare_runs(drifting["a"], drifting["warped"], tmp_path, align="windowed", window_s=1.0, plots=False)
    assert glob["alignment"]["method"] == "events" and glob["alignment"]["track"] is None
    assert max(j["rmse"] for j in glob["joints"].values()) > 0.08   # up to 80 ms of a 0.5 s trot apart
    assert win["alignment"]["method"] == "windowed" and win["alignment"]["base_method"] == "events"
    assert max(j["rmse"] for j in win["joints"].values()) < 0.01
    assert min(j["pearson_r"] for j in win["joints"].values() if j["pearson_r"] is not None) > 0.99
    tr = win["alignment"]["track"]
    t, shift = np.array(tr["t_s"]), np.array(tr["shift_s"])
    walking = t > 2.5   # the stand ramp (to 2 s) moves slowly and pins the lag less
    np.testing.assert_allclose(shift[walking], _drift_s(t[walking]), atol=0.004)   # the warp, within 1/5 tick
    np.testing.assert_allclose(shift, _drift_s(t), atol=0.01)
    assert tr["drift_s"] == pytest.approx(float(_drift_s(t[-1]) - _drift_s(t[0])), abs=0.01)
    assert tr["stretch"] == pytest.approx(0.01, abs=0.005)
    assert 0.3 < tr["gait_period_s"] < 0.8 and tr["search_s"] == pytest.approx(tr["gait_period_s"] / 2)
    assert not undocumented(win, "compare.md", dynamic=("joints",))   # with the windowed track's keys


def test_windowed_alignment_of_a_run_with_itself_tracks_no_shift(drifting, tmp_path):
    m = compare_runs(drifting["a"], drifting["a"], tmp_path, align="windowed", window_s=1.0, plots=False)
    tr = m["alignment"]["track"]
    assert tr["windows"] >= 10 and tr["shift_min_s"] == tr["shift_max_s"] == 0.0 and tr["drift_s"] == 0.0
    _assert_identical(m, _moving(read_run(drifting["a"])))


def test_windowed_alignment_reports_its_track_in_the_report_and_the_summary(drifting, tmp_path, capsys):
    assert cli.main(["compare", str(drifting["a"]), str(drifting["warped"]), "--out", str(tmp_path), "--align",
                     "windowed", "--window-s", "2"]) == 0
    out = capsys.readouterr().out
    assert "aligned by windowed re-alignment from events on the walk start" in out
    assert re.search(r"windowed: \d+ windows of 2 s .* drift \+0\.\d+ s \(stretch \+\d\.\d+ %\)", out), out
    page = (tmp_path / "report.html").read_text()
    assert "Windowed re-alignment" in page and "stretch (%)" in page
    assert sorted(re.findall(r"<img src='([^']+)'", page)) == ["base.png", "joints.png", "lag.png"]
    with pytest.raises(ConfigError, match="window_s"):
        compare_runs(drifting["a"], drifting["warped"], tmp_path, align="windowed", window_s=-1.0, plots=False)

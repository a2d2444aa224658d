"""`locokit log info` and `locokit log recover` on whole, cut and wrong files."""

from __future__ import annotations

import struct

import pytest
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Message
from mcap.stream_reader import StreamReader

from bus.errors import ConfigError
from deploy import cli
from deploy.log_reader import read_run
from deploy.log_tools import log_info, recover_log
from tests.deploy.mcap_samples import lockstep_log, read_messages
from tests.docs_fields import undocumented

TICKS = 200  # 4 s at 50 Hz
PER_TICK = ("sensors", "truth", "state", "joint_command", "status")


@pytest.fixture(scope="module")
def log(tmp_path_factory):
    return lockstep_log(tmp_path_factory.mktemp("logs") / "run.mcap", seed=0)


@pytest.fixture
def cut(log, tmp_path):
    data = log.read_bytes()
    path = tmp_path / "cut.mcap"
    path.write_bytes(data[: len(data) // 2])
    return path


def _stream_reader_count(path) -> int:
    """What mcap's own StreamReader gets from a cut file before it stops (whole chunks only)."""
    n = 0
    with path.open("rb") as fh:
        try:
            for rec in StreamReader(fh).records:
                n += isinstance(rec, Message)
        except (McapError, ValueError, EOFError, struct.error):
            pass
    return n


def test_info_summarises_topics_rates_duration_events_and_metadata(log):
    s = log_info(log)
    assert s["complete"] and s["robot_id"] == "a1"
    topics = {t["topic"]: t for t in s["topics"]}
    for name in PER_TICK:
        t = topics[f"locokit/a1/{name}"]
        assert t["count"] == TICKS and t["rate_hz"] == pytest.approx(50.0), name
        assert t["schema"].startswith("locokit.")
    assert s["duration_s"] == pytest.approx(3.98)
    assert [(e["kind"], e["rule"], e["t_s"]) for e in s["events"]] == [("mode", "stand", 0.0), ("mode", "walk", 2.0)]
    md = s["metadata"]
    assert md["robot"] == "a1" and md["seed"] == 0 and md["lockstep"] is True and md["twist"] == [0.4, 0.0, 0.0]
    assert s["messages"] == len(read_messages(log))
    assert not undocumented(s, "compare.md")   # `log info --json` is this summary


def test_info_on_a_cut_file_summarises_what_is_readable(cut):
    s = log_info(cut)
    assert not s["complete"] and "cut inside a chunk record" in s["stop_reason"]
    counts = {t["topic"]: t["count"] for t in s["topics"]}
    assert 0 < counts["locokit/a1/sensors"] < TICKS
    assert [e["rule"] for e in s["events"]][:1] == ["stand"]
    assert s["metadata"]["robot"] == "a1"


def test_recover_writes_a_valid_file_missing_only_the_cut_part(log, cut, tmp_path):
    out = tmp_path / "recovered.mcap"
    r = recover_log(cut, out)
    assert not r["input_complete"] and r["output"] == str(out)
    original = read_messages(log)
    recovered = read_messages(out)  # make_reader: needs the summary and footer a valid file has
    assert recovered == original[: len(recovered)]
    assert r["messages"] == len(recovered) and r["orphaned"] == 0
    # Everything in the chunks before the cut, and what the cut chunk's whole blocks hold.
    assert len(recovered) >= _stream_reader_count(cut) > 0
    assert len(recovered) < len(original)
    with out.open("rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    with log.open("rb") as fh:
        schemas = {s.name: s.data for s in make_reader(fh).get_summary().schemas.values()}
    assert summary.statistics.message_count == len(recovered)
    kept = {s.name: s.data for s in summary.schemas.values()}
    assert {"locokit.Event", "locokit.SensorFrame"} <= set(kept) and all(schemas[n] == d for n, d in kept.items())
    assert meta["locokit"]["seed"] == "0"
    assert read_run(out).end.complete


def test_recover_of_a_whole_file_keeps_every_message(log, tmp_path):
    r = recover_log(log, tmp_path / "copy.mcap")
    assert r["input_complete"] and read_messages(tmp_path / "copy.mcap") == read_messages(log)
    assert r["topics"]["locokit/a1/sensors"] == TICKS


def test_recover_defaults_beside_the_input_and_refuses_to_overwrite_it(cut):
    r = recover_log(cut)
    assert r["output"] == str(cut.with_name("cut.recovered.mcap"))
    with pytest.raises(ConfigError, match="other than the input"):
        recover_log(cut, cut)


def test_a_file_cut_inside_its_header_recovers_to_an_empty_valid_log(log, tmp_path):
    stub = tmp_path / "stub.mcap"
    stub.write_bytes(log.read_bytes()[:12])
    r = recover_log(stub, tmp_path / "empty.mcap")
    assert r["messages"] == 0 and read_messages(tmp_path / "empty.mcap") == []


def test_the_commands_print_summaries(log, cut, tmp_path, capsys):
    assert cli.main(["log", "info", str(cut)]) == 0
    out = capsys.readouterr().out
    assert "CUT:" in out and "locokit/a1/sensors" in out and "idle -> stand" in out
    assert cli.main(["log", "recover", str(cut), str(tmp_path / "r.mcap")]) == 0
    assert "recovered" in capsys.readouterr().out


def test_a_missing_or_non_mcap_file_is_a_config_error_naming_it(tmp_path, capsys):
    text = tmp_path / "notes.txt"
    text.write_text("hello\n")
    with pytest.raises(ConfigError, match=r"notes\.txt: not an MCAP file: expected the magic bytes"):
        log_info(text)
    with pytest.raises(ConfigError, match=r"absent\.mcap: expected an MCAP log .* got no such file"):
        recover_log(tmp_path / "absent.mcap")
    for argv in (["log", "info", str(text)], ["log", "recover", str(tmp_path / "absent.mcap")]):
        assert cli.main(argv) == 2
        err = capsys.readouterr().err
        assert err.startswith("ConfigError: ") and str(tmp_path) in err

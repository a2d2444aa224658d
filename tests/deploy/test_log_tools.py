"""`locokit log info` and `locokit log recover` on whole, cut and wrong files."""

from __future__ import annotations

import struct

import pytest
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Message
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType

from bus.errors import ConfigError
from deploy import cli
from deploy.log_reader import read_run
from deploy.log_tools import log_info, recover_log
from tests.deploy.mcap_samples import lockstep_log, mutated_log, read_messages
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


# Damaged files and malformed messages (found by fuzzing the log tools, 2026-12-25): each gave a traceback, refused
# the whole log for one bad message, or read wrong numbers in silence.

def _flipped(log, tmp_path, at: float, n: int = 8):
    data = bytearray(log.read_bytes())
    k = int(len(data) * at)
    data[k:k + n] = bytes(b ^ 0xFF for b in data[k:k + n])
    path = tmp_path / "flipped.mcap"
    path.write_bytes(bytes(data))
    return path


def test_a_damaged_chunk_is_skipped_and_named_and_the_rest_reads(log, tmp_path, capsys):
    whole = log_info(log)
    info = log_info(_flipped(log, tmp_path, 0.5))   # zstd: "Data corruption detected" until now
    assert info["complete"] and len(info["skipped"]) == 1 and "chunk record at byte" in info["skipped"][0]
    assert 0 < info["messages"] < whole["messages"]
    assert cli.main(["log", "info", str(tmp_path / "flipped.mcap")]) == 0
    out = capsys.readouterr().out
    assert "skipped a damaged chunk record at byte" in out
    assert out.splitlines()[0].endswith(", complete, DAMAGED: 1 record skipped (below)")   # "complete" alone before
    result = recover_log(tmp_path / "flipped.mcap", tmp_path / "r.mcap")
    assert result["skipped"] == info["skipped"] and result["messages"] == info["messages"]


def test_an_uncompressed_chunk_whose_checksum_fails_is_skipped(log, tmp_path):
    plain = mutated_log(log, tmp_path / "plain.mcap", lambda topic, i, t, d: [(t, d)], compression=CompressionType.NONE)
    assert log_info(plain)["skipped"] == []
    data = bytearray(plain.read_bytes())
    k = data.index(b'"q":[', len(data) // 2) + 6   # a digit of a joint angle, mid-file
    data[k] = ord("7") if data[k] != ord("7") else ord("8")   # still JSON, still a sensor frame: only the CRC tells
    (tmp_path / "bad_crc.mcap").write_bytes(bytes(data))
    bad = log_info(tmp_path / "bad_crc.mcap")   # "complete", with the changed angle read as logged, until now
    assert len(bad["skipped"]) == 1 and "CRC-32" in bad["skipped"][0]


def test_a_length_field_past_the_end_of_the_file_ends_the_scan_without_a_traceback(log, tmp_path):
    data = bytearray(log.read_bytes())
    data[9:17] = (2**62).to_bytes(8, "little")   # the header record's length: OverflowError until now
    (tmp_path / "long.mcap").write_bytes(bytes(data))
    with pytest.raises(ConfigError, match=r"long\.mcap: expected locokit channels .* cut inside a header record"):
        log_info(tmp_path / "long.mcap")


def test_malformed_messages_are_counted_and_dropped_and_the_log_still_reads(log, tmp_path, capsys):
    def damaged(topic, i, t, data):
        if topic.endswith("/sensors") and i == 10:
            return [(t, data.replace(b'"q":[', b'"q":[1.0,', 1))]      # 13 joint angles
        if topic.endswith("/sensors") and i == 11:
            return [(t, b"{nope")]
        if topic.endswith("/state") and i == 12:
            return [(t, data.replace(b'"base_quat":[', b'"base_quat":["a",', 1))]
        if topic.endswith("/events") and i == 0:
            return [(t, data), (t, b'{"kind": "nonsense"}')]
        return [(t, data)]

    bad = mutated_log(log, tmp_path / "bad.mcap", damaged)
    whole, run = read_run(log), read_run(bad)
    assert len(run.series["sensors"]) == len(whole.series["sensors"]) - 2
    assert len(run.series["state"]) == len(whole.series["state"]) - 1
    assert {k: m.count for k, m in run.malformed.items()} == {"sensors": 2, "state": 1, "events": 1}
    assert "q: expected a list of 12 numbers" in run.malformed["sensors"].first_error
    assert cli.main(["log", "info", str(bad)]) == 0   # a DecodeError refused the whole file until now
    out = capsys.readouterr().out
    assert "dropped 2 malformed sensors messages" in out and "dropped 1 malformed events message" in out
    info = log_info(bad)
    assert info["malformed"]["state"]["count"] == 1 and not undocumented(info, "compare.md")
    assert cli.main(["compare", str(log), str(bad), "--out", str(tmp_path / "cmp")]) == 0
    out = capsys.readouterr().out
    assert "B: dropped 2 malformed sensors messages (the first at" in out and "A: dropped" not in out


def test_messages_out_of_log_time_order_are_read_in_order(log, tmp_path):
    ends = log_info(log)
    reversed_log = mutated_log(log, tmp_path / "rev.mcap", lambda topic, i, t, d: [(10**10 - t, d)])
    info = log_info(reversed_log)   # "-2.00 s (3.00 .. 1.00 s)" until now
    assert info["duration_s"] == pytest.approx(ends["duration_s"])
    s = read_run(reversed_log).series["sensors"]
    assert (s.t_s[1:] >= s.t_s[:-1]).all()


def test_recover_refuses_an_output_it_cannot_write_before_reading(log, tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        recover_log(log, tmp_path / "no" / "x.mcap")        # FileNotFoundError until now
    (tmp_path / "dir.mcap").mkdir()
    with pytest.raises(ConfigError, match="is a folder"):
        recover_log(log, tmp_path / "dir.mcap")             # IsADirectoryError, and a .part left behind
    assert not list(tmp_path.glob("*.part"))


def test_a_reader_that_stops_reading_is_no_traceback(log):
    import subprocess
    import sys

    out = subprocess.run(f"{sys.executable} -m deploy.cli log info {log} | head -1", shell=True, capture_output=True,
                         text=True, timeout=60)
    assert out.stdout.startswith(str(log)) and "Traceback" not in out.stderr and "BrokenPipe" not in out.stderr

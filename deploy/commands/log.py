"""`locokit log info FILE` and `locokit log recover IN [OUT]`."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from deploy.log_tools import log_info, recover_log
from deploy.progress import byte_bar


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="locokit log", description="Inspect and repair MCAP logs (docs/compare.md).")
    sub = p.add_subparsers(dest="action", required=True)
    info = sub.add_parser("info", help="topics (counts, rates), duration, events and metadata of a log, even a cut one")
    info.add_argument("file", type=Path)
    info.add_argument("--json", action="store_true", help="print the summary as JSON")
    rec = sub.add_parser("recover", help="rewrite a cut log (killed writer) as a valid MCAP, up to the cut")
    rec.add_argument("input", type=Path)
    rec.add_argument("output", type=Path, nargs="?", help="default: <input stem>.recovered.mcap beside the input")
    for s in (info, rec):
        s.add_argument("--progress", choices=("auto", "on", "off"), default="auto",
                       help="progress bar while reading (auto: when stderr is a terminal)")
    return p


def format_info(s: dict) -> str:
    state = "complete" if s["complete"] else f"CUT: {s['stop_reason']}"
    if s["skipped"]:   # whole to its end, but not all of it read: "complete" alone would say nothing was lost
        n = len(s["skipped"])
        state += f", DAMAGED: {n} record{'s' if n > 1 else ''} skipped (below)"
    md = s["metadata"]
    lines = [f"{s['path']}: {s['bytes']} bytes, {state}",
             f"  robot {md['robot'] or '?'} (id {s['robot_id']}), config {md['config'] or '?'}, seed {md['seed']}, "
             f"lockstep {md['lockstep']}, mode {md['mode']}, twist {md['twist']}",
             f"  bridge {md['bridge'] or '?'}, estimator {md['estimator'] or '?'}, "
             f"policy sha256 {(md['policy_sha256'] or '')[:12] or '-'}, locokit {md['locokit_version'] or '?'}",
             f"  {s['messages']} messages over {s['duration_s']:.2f} s ({s['start_s']:.2f} .. {s['end_s']:.2f} s)",
             "  topics:"]
    for t in s["topics"]:
        rate = f"{t['rate_hz']:7.2f} Hz" if t["rate_hz"] is not None else "      - Hz"
        lines.append(f"    {t['topic']:<32} {t['count']:>8}  {rate}  {t['schema']}")
    lines += [f"  skipped a damaged {d}" for d in s["skipped"]]
    lines += [f"  dropped {m['count']} malformed {topic} message{'s' if m['count'] > 1 else ''} (the first at "
              f"{m['first_s']:.3f} s: {m['first_error']})" for topic, m in s["malformed"].items()]
    lines.append(f"  events ({len(s['events'])}):")
    lines += [f"    {e['t_s']:8.2f} s  {e['kind']:<8} {e['rule']:<12} {e['detail']}" for e in s["events"]]
    if md["other_records"]:
        lines.append(f"  other metadata records: {', '.join(md['other_records'])}")
    return "\n".join(lines)


def format_recovery(r: dict) -> str:
    state = "was complete" if r["input_complete"] else f"was cut ({r['stop_reason']})"
    span = f"{r['start_s']:.2f} .. {r['end_s']:.2f} s" if r["start_s"] is not None else "no messages"
    lines = [f"locokit log recover: {r['input']} {state}",
             f"  recovered {r['messages']} messages ({span}) from {r['bytes_read']} of {r['bytes']} bytes "
             f"-> {r['output']}"]
    if r["orphaned"]:
        lines.append(f"  dropped {r['orphaned']} messages whose channel record was lost")
    lines += [f"  skipped a damaged {d}" for d in r["skipped"]]
    lines += [f"    {topic:<32} {n:>8}" for topic, n in r["topics"].items()]
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    args = parser().parse_args(argv)
    enabled = {"auto": None, "on": True, "off": False}[args.progress]
    if args.action == "info":
        with byte_bar(f"reading {args.file.name}", enabled=enabled) as bar:
            summary = log_info(args.file, progress=bar)
        print(json.dumps(summary, indent=2) if args.json else format_info(summary))
    else:
        with byte_bar(f"recovering {args.input.name}", enabled=enabled) as bar:
            result = recover_log(args.input, args.output, progress=bar)
        print(format_recovery(result))
    return 0

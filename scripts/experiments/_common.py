"""What every experiment script shares: running locokit, reading its JSON, writing a results table.

Each script regenerates its table from scratch (trains what it needs, runs the campaigns) and writes
`docs/experiments/<name>.md` (the table, the commands, the date) and `<name>.json` (every figure).
`--quick` runs smaller budgets (fewer iterations and trials) for a look; the committed tables say
which budget made them.
"""

from __future__ import annotations

import argparse
import datetime
import json
import shlex
import subprocess
import sys
import time
import tomllib
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]
LOCOKIT = ROOT / ".venv" / "bin" / "locokit"
OUT = ROOT / "docs" / "experiments"
RUNS = ROOT / "runs" / "experiments"

ROBOTS = {
    "anymal_c": {"run": "configs/anymal_c_sim.toml", "attack": "configs/attack/anymal_c_base_force.toml",
                 "adversary": "configs/adversaries/anymal_c_base_force/adversary.toml",
                 "attack_forward": "configs/attack/anymal_c_base_force_forward.toml",
                 "adversary_forward": "configs/adversaries/anymal_c_base_force_forward/adversary.toml",
                 "train": "configs/train/anymal_c_flat.toml", "policy": "configs/policies/anymal_c_flat/policy.toml",
                 "attack_forward_push": "configs/attack/anymal_c_push_base_force_forward.toml",
                 "adversary_forward_push": "configs/adversaries/anymal_c_push_base_force_forward/adversary.toml"},
    "a1": {"run": "configs/a1_sim.toml", "attack": "configs/attack/a1_base_force.toml",
           "adversary": "configs/adversaries/a1_base_force/adversary.toml",
           "attack_forward": "configs/attack/a1_base_force_forward.toml",
           "adversary_forward": "configs/adversaries/a1_base_force_forward/adversary.toml",
           "train": "configs/train/a1_flat.toml", "policy": "configs/policies/a1_flat/policy.toml",
           "attack_forward_push": "configs/attack/a1_push_base_force_forward.toml",
           "adversary_forward_push": "configs/adversaries/a1_push_base_force_forward/adversary.toml"},
}

# The experiments stand on the trained policies (anymal_c_flat, a1_flat): their adversaries were trained against
# them (each attack config's `policy`). The run configs name the push-finetuned defaults (docs/training.md), so every
# campaign is given its robot's trained policy explicitly unless it names another.
POLICY_OF_RUN = {r["run"]: r["policy"] for r in ROBOTS.values()}


def attacked_policy(attack_config: str) -> str:
    """The policy an attack config's adversary is trained against (its `policy`), relative to the repository root:
    for the push-finetuned setting, ANYmal C's default and the A1's a1_flat_push (its default until 2026-12-24; no
    adversary trained here fells a1_flat_700_push, docs/experiments.md)."""
    path = ROOT / attack_config
    with path.open("rb") as fh:
        policy = tomllib.load(fh)["policy"]
    return str((path.parent / policy).resolve().relative_to(ROOT))


def parser(description: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--robot", choices=sorted(ROBOTS), default="anymal_c", help="default anymal_c (the paper's)")
    p.add_argument("--trials", type=int, default=1000, help="campaign trials per row (default 1000)")
    p.add_argument("--quick", action="store_true", help="small budgets for a look (not the committed tables)")
    return p


def locokit(*args: Any, log: list[str]) -> None:
    cmd = [str(LOCOKIT), *(str(a) for a in args)]
    # the table's commands run from the repository root of any checkout: paths under it are shown relative
    shown = "locokit " + shlex.join(c.replace(f"{ROOT}/", "") for c in cmd[1:])
    log.append(shown)
    print(f"$ {shown}", flush=True)
    t0 = time.monotonic()
    subprocess.run(cmd, cwd=ROOT, check=True)
    print(f"  ({time.monotonic() - t0:.0f} s)", flush=True)


def campaign(run_config: str, attack: str, trials: int, json_path: Path, *, log: list[str],
             policy: str | None = None, extra: tuple[str, ...] = ()) -> dict[str, Any]:
    shown = json_path.relative_to(ROOT) if json_path.is_relative_to(ROOT) else json_path   # a card quotes it
    args = ["campaign", "--config", run_config, "--attack", attack, "--trials", trials, "--json", shown, *extra]
    if policy := policy or POLICY_OF_RUN.get(run_config):
        args += ["--policy", policy]
    locokit(*args, log=log)
    return json.loads(json_path.read_text())


def train_adversary(config: str, name: str, *, log: list[str], quick: bool, overrides: tuple[str, ...] = (),
                    policy: str | None = None) -> Path:
    """Train into runs/experiments/<name>; returns the exported contract."""
    run_dir, export_dir = RUNS / name / "run", RUNS / name / "export"
    args = ["train-adversary", "--config", config, "--run-dir", run_dir, "--export-dir", export_dir, "--no-progress",
            *overrides]
    if policy:
        args += ["--policy", policy]
    if quick:
        args += ["--max-iterations", 20]
    locokit(*args, log=log)
    return export_dir / "adversary.toml"


def last_line(run_dir: Path) -> dict[str, Any]:
    return json.loads((run_dir / "progress.jsonl").read_text().splitlines()[-1])


def fmt(v: Any, spec: str = ".2f") -> str:
    return "-" if v is None else format(v, spec)


def write(name: str, title: str, header: list[str], rows: list[list[str]], *, log: list[str], notes: str,
          data: dict[str, Any], quick: bool) -> Path:
    OUT.mkdir(parents=True, exist_ok=True)
    lines = [f"# {title}", "", notes.strip(), "",
             "| " + " | ".join(header) + " |", "| " + " | ".join("---" for _ in header) + " |"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    script = Path(sys.argv[0]).resolve().relative_to(ROOT)
    lines += ["", f"Made by `python {script} {shlex.join(sys.argv[1:])}` on {datetime.date.today()}"
              + (" (--quick: small budgets, not the committed figures)" if quick else "") + ", which ran:", "",
              "```", *log, "```", ""]
    path = OUT / f"{name}.md"
    path.write_text("\n".join(lines))
    (OUT / f"{name}.json").write_text(json.dumps(data, indent=2, default=str) + "\n")
    print(path.read_text())
    return path


def derived_config(base: str, name: str, changes: dict[str, dict[str, Any]]) -> str:
    """A copy of training config `base` with tables changed (e.g. {"adversary": {"outputs": [...]}}), written to
    runs/experiments/<name>/config.toml with its paths made absolute; returns its path."""
    import tomllib

    import tomli_w

    src = ROOT / base
    raw = tomllib.loads(src.read_text())
    for key in ("robot", "policy", "run_dir", "export_dir"):
        raw[key] = str((src.parent / raw[key]).resolve())
    for table, values in changes.items():
        raw.setdefault(table, {}).update(values)
    path = RUNS / name / "config.toml"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(tomli_w.dumps(raw))
    return str(path)

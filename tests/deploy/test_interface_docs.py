"""The documented interfaces are the real ones: every flag written after `locokit <command>` in the README, docs/,
scripts/ or a committed card or config is one of that command's options; every option and every config key is
documented."""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import re
import typing
from pathlib import Path

from deploy.cli import COMMANDS
from deploy.config import RobotConfig, _RunFile
from deploy.training.adversary_config import _AdversaryFile
from deploy.training.config import _TrainFile
from deploy.training.robustify import _RobustifyFile
from hw_bridge.imu_config import ImuConfig

ROOT = Path(__file__).resolve().parents[2]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
WRITTEN = [*DOCS, *sorted((ROOT / "configs").rglob("*.md")), *sorted((ROOT / "configs").rglob("*.toml")),
           *sorted((ROOT / "scripts").rglob("*.sh"))]
_COMMAND = re.compile(r"locokit (" + "|".join(sorted(map(re.escape, COMMANDS), key=len, reverse=True)) + r")\b")
_FLAG = re.compile(r"(?<![\w-])--[a-z][a-z0-9-]*")
# where one command line ends inside a sentence or a shell line: the next command, a shell operator, prose
_END = re.compile(r"\s(?:;|&&|\||&)\s|, then |\. |\)\.")


def _options(p: argparse.ArgumentParser) -> set[str]:
    found = set()
    for action in p._actions:
        found.update(action.option_strings)
        if isinstance(action, argparse._SubParsersAction):   # `locokit log info|recover`
            for sub in action.choices.values():
                found |= _options(sub)
    return found


OPTIONS = {name: _options(importlib.import_module(module).parser()) for name, (module, _) in COMMANDS.items()}


def _command_lines(path: Path):
    """(line number, command, the text of its command line) for every `locokit <command>` in a file: inline code
    to its closing backtick; in a code block, with its continuation lines (a trailing backslash, or an indented
    line of [optional flags] under a synopsis)."""
    lines = path.read_text().splitlines()
    for i, line in enumerate(lines):
        for m in _COMMAND.finditer(line):
            text = line[m.end():]
            if line[:m.start()].count("`") % 2:
                text = text.split("`")[0]
            else:
                j = i
                while j + 1 < len(lines) and (text.rstrip().endswith("\\") or re.match(r"^\s+\[", lines[j + 1])):
                    j += 1
                    text += " " + lines[j]
            text = _END.split(text)[0]
            if later := _COMMAND.search(text):
                text = text[:later.start()]
            yield i + 1, m.group(1), text


def test_every_documented_flag_is_an_option_of_its_command():
    checked, wrong = 0, []
    for path in WRITTEN:
        for line, command, text in _command_lines(path):
            for flag in _FLAG.findall(text):
                checked += 1
                if flag not in OPTIONS[command]:
                    wrong.append(f"{path.relative_to(ROOT)}:{line}: locokit {command} {flag}")
    assert checked > 300, f"only {checked} documented flags found: the command-line pattern no longer matches the docs"
    assert not wrong, "flags the commands do not have:\n" + "\n".join(wrong)


def test_every_option_of_every_command_is_documented():
    text = "".join(p.read_text() for p in DOCS)
    missing = {name: sorted(o for o in opts if o.startswith("--") and o != "--help" and o not in text)
               for name, opts in OPTIONS.items()}
    assert not {k: v for k, v in missing.items() if v}, f"options in no doc: {missing}"


def test_docs_cli_md_has_a_section_for_every_command():
    cli = (ROOT / "docs" / "cli.md").read_text()
    assert not [name for name in COMMANDS if f"`locokit {name}`" not in cli]


def _keys(cls: type, where: str, seen: set[type]):
    """(dotted key, name) of every field of a config dataclass and of the dataclasses its fields hold."""
    if cls in seen:
        return
    seen.add(cls)
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        yield f"{where}.{f.name}", f.name
        for t in (hints[f.name], *typing.get_args(hints[f.name])):
            for inner in (t, *typing.get_args(t)):
                if isinstance(inner, type) and dataclasses.is_dataclass(inner):
                    yield from _keys(inner, f"{where}.{f.name}", seen)


def test_every_config_key_is_named_in_the_docs():
    # a key counts as documented where it is written in code (`key`, or inside `[table] key = ...`) in prose or
    # tables; code blocks do not count, since an example config is not its explanation
    words = {w for p in DOCS for line in p.read_text().splitlines() if not line.startswith("```")
             for span in re.findall(r"`([^`]+)`", line) for w in re.findall(r"[A-Za-z_]\w*", span)}
    seen: set[type] = set()
    keys = [k for cls, where in ((_RunFile, "run config"), (RobotConfig, "robot file"), (_TrainFile, "training config"),
                                 (_AdversaryFile, "adversary config"), (_RobustifyFile, "robustify config"),
                                 (ImuConfig, "[imu] table"))
            for k in _keys(cls, where, seen)]
    assert len(keys) > 250, f"only {len(keys)} config keys found"
    missing = [dotted for dotted, name in keys if name not in words]
    assert not missing, f"config keys in no doc: {missing}"

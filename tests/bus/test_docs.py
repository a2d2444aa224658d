"""docs/bus.md documents every message field and every topic (the wire contract must not drift)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from bus.topics import TOPICS

DOC = (Path(__file__).resolve().parents[2] / "docs" / "bus.md").read_text()


def test_every_topic_and_message_field_is_in_docs_bus_md():
    for topic, msg_type in TOPICS.items():
        assert f"| `{topic}` | `{msg_type.__name__}` |" in DOC, topic
        start = DOC.index(f"### `{msg_type.__name__}`")
        section = DOC[start:DOC.find("\n### ", start + 1)]
        missing = [f.name for f in dataclasses.fields(msg_type)
                   if f.name not in ("t", "tick") and f"| `{f.name}` |" not in section]
        assert not missing, f"{msg_type.__name__}: fields {missing} are not in docs/bus.md"

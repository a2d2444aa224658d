"""Whether a command's JSON output is documented: every key, at every depth, named in code in its doc."""

from __future__ import annotations

import re
from functools import cache
from pathlib import Path
from typing import Any

DOCS = Path(__file__).resolve().parents[1] / "docs"


@cache
def code_words(doc: str) -> frozenset[str]:
    """The identifiers written in `code` on a prose or table line of docs/<doc> (code blocks are examples, not
    explanations, so they do not count)."""
    lines = (DOCS / doc).read_text().splitlines()
    return frozenset(w for line in lines if not line.startswith("```")
                     for span in re.findall(r"`([^`]+)`", line) for w in re.findall(r"[A-Za-z_]\w*", span))


def undocumented(obj: Any, doc: str, dynamic: tuple[str, ...] = ()) -> list[str]:
    """Dotted paths of the keys of `obj` (dicts, and the dicts in lists) that docs/<doc> does not name. The keys
    directly under a key in `dynamic` are data (joint names, bus names, group names), so only their contents are
    checked."""
    words, missing = code_words(doc), []

    def walk(o: Any, path: str, data_keys: bool) -> None:
        if isinstance(o, dict):
            for k, v in o.items():
                where = f"{path}.{k}" if path else str(k)
                if not data_keys and str(k) not in words:
                    missing.append(where)
                walk(v, where, str(k) in dynamic)
        elif isinstance(o, list):
            for item in o:
                walk(item, f"{path}[]", False)

    walk(obj, "", False)
    return sorted(set(missing))

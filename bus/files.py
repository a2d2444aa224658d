"""Writing a set of files that belong together (an exported network and its contract) all or nothing."""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

from bus.errors import ConfigError


@contextlib.contextmanager
def replacing_files(out_dir: Path, name: str) -> Iterator[Path]:
    """A staging folder inside `out_dir` (made if need be) to write and check the files in. On a clean exit each
    is moved over its namesake in `out_dir`; on an exception none is. A refused export thus leaves the export it
    would have replaced (a committed policy, say) as it was, never a new network beside an old contract."""
    out_dir.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{name}-staging-", dir=out_dir))
    try:
        yield staging
        for path in sorted(staging.iterdir()):
            os.replace(path, out_dir / path.name)   # same file system: each move is atomic
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def existing_file(path: Path | str, what: str) -> Path:
    """`path` if it is a file; else a ConfigError naming `what` (a flag or key) and whether the path is a folder
    or not there at all."""
    path = Path(path)
    if path.is_dir():
        raise ConfigError(f"{what}: {path} is a folder; expected a file")
    if not path.is_file():
        raise ConfigError(f"{what}: no such file {path}")
    return path

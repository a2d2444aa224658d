"""A tqdm bar over a file's bytes, as the ProgressFn that the log readers call per record."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

from tqdm import tqdm

from deploy.mcap_scan import ProgressFn


@contextmanager
def byte_bar(desc: str, *, enabled: bool | None = None) -> Iterator[ProgressFn]:
    """Yields a ProgressFn drawing a bar on stderr. enabled=None: only when stderr is a terminal (tqdm's rule)."""
    with tqdm(desc=desc, unit="B", unit_scale=True, unit_divisor=1024, leave=False,
              disable=None if enabled is None else not enabled) as bar:

        def update(done: int, total: int) -> None:
            if bar.total != total:
                bar.total = total
            bar.update(done - bar.n)

        yield update

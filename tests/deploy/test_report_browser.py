"""The compare report opens in a real browser (headless Chromium) and shows every plot."""

from __future__ import annotations

import pytest

from deploy.compare import compare_runs
from scripts.check_report import check_report, find_chromium
from tests.deploy.mcap_samples import lockstep_log

CHROMIUM = find_chromium()


@pytest.mark.skipif(CHROMIUM is None, reason="needs Chromium (apt-get install chromium); see docs/compare.md")
def test_the_report_shows_every_plot_in_chromium(tmp_path):
    a = lockstep_log(tmp_path / "a.mcap", seed=0, duration_s=3.0)
    b = lockstep_log(tmp_path / "b.mcap", seed=1, duration_s=3.0)
    m = compare_runs(a, b, tmp_path / "cmp")
    total, shown, broken = check_report(tmp_path / "cmp" / "report.html", CHROMIUM)
    assert total == len(m["plots"]) > 0 and shown == total, broken

"""Open a `locokit compare` report in headless Chromium: does every plot load and show?

    .venv/bin/python scripts/check_report.py cmp_ab/report.html [--screenshot report.png]

Needs Chromium (Debian: `apt-get install chromium`). A copy of the report, with a few lines of
script added at its end, is loaded from disk; once the page has loaded, the script counts the
images that decoded with a size, and headless Chromium's DOM dump carries the answer back.
Exit status 0 when every image shows, 1 otherwise, 2 without Chromium.
"""

from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import sys
from pathlib import Path

CHECK = """<script>
window.addEventListener("load", () => {
  const imgs = Array.from(document.images);
  const bad = imgs.filter(i => !(i.complete && i.naturalWidth > 0)).map(i => i.getAttribute("src"));
  const out = document.createElement("pre");
  out.id = "locokit-check";
  out.textContent = `images ${imgs.length} shown ${imgs.length - bad.length} broken ${JSON.stringify(bad)}`;
  document.body.appendChild(out);
});
</script>"""
RESULT = re.compile(r'<pre id="locokit-check">images (\d+) shown (\d+) broken (.*?)</pre>', re.S)


def find_chromium() -> str | None:
    return next((p for p in (shutil.which(n) for n in ("chromium", "chromium-browser", "google-chrome")) if p), None)


def check_report(report: Path, chromium: str, screenshot: Path | None = None) -> tuple[int, int, str]:
    """(images, images shown, the broken ones) of `report` as Chromium renders it."""
    page = report.with_name(f".{report.stem}.check.html")  # beside it: the plots' relative paths still resolve
    page.write_text(report.read_text().replace("</body>", CHECK + "</body>"))
    flags = [chromium, "--headless", "--disable-gpu", "--no-sandbox", "--allow-file-access-from-files",
             "--virtual-time-budget=10000"]
    try:
        dom = subprocess.run([*flags, "--dump-dom", page.resolve().as_uri()], capture_output=True, text=True,
                             timeout=120).stdout
        if screenshot is not None:
            subprocess.run([*flags, f"--screenshot={screenshot.resolve()}", "--window-size=1400,2400",
                            report.resolve().as_uri()], capture_output=True, timeout=120)
    finally:
        page.unlink(missing_ok=True)
    m = RESULT.search(dom)
    if m is None:
        raise RuntimeError(f"Chromium did not run the check on {report} (no result in its DOM)")
    return int(m.group(1)), int(m.group(2)), m.group(3)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("report", type=Path)
    ap.add_argument("--screenshot", type=Path, help="also save what Chromium shows to this PNG")
    args = ap.parse_args()
    chromium = find_chromium()
    if chromium is None:
        print("check_report: Chromium not found (Debian: apt-get install chromium)", file=sys.stderr)
        return 2
    total, shown, broken = check_report(args.report, chromium, args.screenshot)
    print(f"{args.report}: {shown} of {total} images shown; broken: {broken}")
    return 0 if total > 0 and shown == total else 1


if __name__ == "__main__":
    sys.exit(main())

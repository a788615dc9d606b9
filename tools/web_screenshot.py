"""A screenshot of the live view during a demo flight (docs/web-live-view.png).

    python tools/web_screenshot.py --at 45 --out docs/web-live-view.png

Runs ``gcs demo --http`` on the paper's mission (lockstep), opens the page in Debian's
headless Chromium (Playwright, ``/usr/bin/chromium``) and saves the page once the mission
time reaches ``--at`` seconds; then stops the demo (SIGINT).
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--at", type=float, default=45.0, help="mission time (s) of the picture")
    p.add_argument("--out", default="docs/web-live-view.png")
    p.add_argument("--mission", default="missions/paper-section4.yaml")
    args = p.parse_args()
    from playwright.sync_api import sync_playwright

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    url = f"http://127.0.0.1:{port}/"
    with tempfile.TemporaryDirectory() as tmp:
        demo = subprocess.Popen(
            [sys.executable, "-m", "gcs", "demo", "--mission", args.mission, "--out", tmp,
             "--http", f"127.0.0.1:{port}", "--duration", str(args.at + 30), "--no-progress",
             "--vehicle-port", "24540", "--gcs-port", "24640"],
            cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)},
        )  # fmt: skip
        try:
            for _ in range(600):
                try:
                    urllib.request.urlopen(url, timeout=2).close()
                    break
                except OSError:
                    time.sleep(0.2)
            with sync_playwright() as pw:
                browser = pw.chromium.launch(
                    executable_path="/usr/bin/chromium", args=["--no-sandbox"]
                )
                page = browser.new_page(viewport={"width": 1500, "height": 1000})
                page.goto(url)
                page.wait_for_function(
                    f"() => gcsView.last && gcsView.last.mission_time_s >= {args.at}",
                    timeout=900_000,
                )
                page.wait_for_timeout(500)
                page.screenshot(path=args.out, full_page=True)
                browser.close()
            print(f"wrote {args.out}")
        finally:
            demo.send_signal(signal.SIGINT)
            demo.wait(60)
    return 0


if __name__ == "__main__":
    sys.exit(main())

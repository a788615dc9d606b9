"""The live view in a real browser: Debian's headless Chromium driven by Playwright.

``gcs demo --http`` flies the paper's mission (lockstep); the page must show the vehicles
moving and the error plot growing, a bad upload's errors inline, refuse HOLD without the
operator token, and with it put every vehicle into HOLD (the modes the vehicles report).
A screenshot is kept in ``out/test-artifacts/live-view.png`` (the path is printed).

Playwright's own browser downloads are not used: ``executable_path=/usr/bin/chromium``
(``apt-get install chromium``, as .ci/run does).
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import ports
import pytest
from network_helpers import MISSIONS, free_port_block

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM = "/usr/bin/chromium"
TOKEN = "browser-test-token-0123456789"
ARTIFACT = ROOT / "out" / "test-artifacts" / "live-view.png"
BAD = (
    (MISSIONS / "paper-section4.yaml")
    .read_text()
    .replace("gains: {k1: 0.6", "gains: {k1: -0.6")
    .replace("  speed: 50\n", "  speed: fast\n")
)

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(
        not Path(CHROMIUM).exists(), reason=f"needs Debian's chromium at {CHROMIUM}"
    ),
]


def free_tcp_port() -> int:
    return ports.free_port_block(1, tcp=True)  # (tests/ports.py: no race with port 0)


def wait_http(url: str, proc: subprocess.Popen, timeout: float = 90.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            pytest.fail(f"gcs demo exited with {proc.returncode}: {proc.stderr.read()[-3000:]}")
        try:
            with urllib.request.urlopen(url, timeout=2) as r:
                if r.status == 200:
                    return
        except OSError:
            time.sleep(0.2)
    pytest.fail(f"{url} did not answer within {timeout} s")


@pytest.mark.timeout(360)
def test_the_page_shows_the_flight_refuses_strangers_and_holds_the_fleet(tmp_path):
    from playwright.sync_api import sync_playwright

    port = free_tcp_port()
    vport, gport = free_port_block(6), free_port_block(6)
    url = f"http://127.0.0.1:{port}/"
    env = {**os.environ, "FORMATION_HTTP_TOKEN": TOKEN, "PYTHONPATH": str(ROOT)}
    demo = subprocess.Popen(
        [sys.executable, "-m", "gcs", "demo", "--out", str(tmp_path / "demo"), "--http",
         f"127.0.0.1:{port}", "--vehicle-port", str(vport), "--gcs-port", str(gport),
         "--duration", "60", "--speed", "4", "--no-progress"],
        cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        wait_http(url, demo)
        with sync_playwright() as pw:
            browser = pw.chromium.launch(
                executable_path=CHROMIUM, headless=True, args=["--no-sandbox"]
            )
            page = browser.new_page(viewport={"width": 1500, "height": 1000})
            errors: list[str] = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(url)
            # flying, with a few points of the error series
            page.wait_for_function(
                "() => gcsView.last && gcsView.last.flying && gcsView.history.length > 3",
                timeout=120_000,
            )
            first = page.evaluate("() => [gcsView.last.vehicles, gcsView.history.length]")
            page.wait_for_function(
                "(n) => gcsView.history.length > n + 5", arg=first[1], timeout=60_000
            )
            later = page.evaluate("() => [gcsView.last.vehicles, gcsView.history.length]")
            moved = [a[3:5] != b[3:5] for a, b in zip(first[0], later[0], strict=True)]
            assert all(moved), (first[0], later[0])
            assert page.locator("#mission").inner_text() == "paper-section4"
            assert page.locator("#links tbody tr").count() == 6
            # the canvases are drawn (not blank)
            blank = page.evaluate(
                """() => ["top", "errors", "graph"].filter((id) => {
                    const c = document.getElementById(id);
                    const d = c.getContext("2d").getImageData(0, 0, c.width, c.height).data;
                    for (let k = 3; k < d.length; k += 4) if (d[k]) return false;
                    return true; })"""
            )
            assert blank == []

            # HOLD without the token: refused, nothing held
            page.click("#hold")
            page.wait_for_function(
                "() => document.getElementById('action-msg').textContent.includes('401')"
            )
            assert page.evaluate("() => gcsView.last.hold") is False

            # a bad upload, with the token: its errors inline, file:line: key.path
            page.fill("#token", TOKEN)
            page.set_input_files(
                "#mission-file",
                files=[{"name": "bad.yaml", "mimeType": "text/yaml", "buffer": BAD.encode()}],
            )
            page.click("#upload")
            page.wait_for_selector("#upload-errors li")
            shown = page.locator("#upload-errors li").all_inner_texts()
            assert any(e.startswith("bad.yaml:27: reference.speed:") for e in shown), shown
            assert any(e.startswith("bad.yaml:31: gains.k1:") for e in shown), shown

            # HOLD with the token: every vehicle reports HOLD
            page.click("#hold")
            page.wait_for_function(
                "() => gcsView.last.hold && gcsView.last.modes.HOLD === gcsView.last.n",
                timeout=60_000,
            )
            assert page.locator("#hold-badge").is_visible()
            ARTIFACT.parent.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(ARTIFACT), full_page=True)
            shutil.copy(ARTIFACT, tmp_path / ARTIFACT.name)
            print(f"screenshot: {ARTIFACT}")

            page.click("#resume")
            page.wait_for_function(
                "() => !gcsView.last.hold && gcsView.last.modes.OFFBOARD === gcsView.last.n",
                timeout=60_000,
            )
            events = page.locator("#events li").all_inner_texts()
            assert any("operator: HOLD all" in e for e in events), events
            assert any("upload: bad.yaml refused (invalid)" in e for e in events), events
            assert errors == []
            browser.close()
    finally:
        if demo.poll() is None:
            demo.send_signal(signal.SIGINT)
            try:
                demo.wait(30)
            except subprocess.TimeoutExpired:
                demo.kill()
                demo.wait()
    assert demo.returncode in (0, 130), demo.stderr.read()[-3000:]

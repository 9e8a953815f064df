"""Looked at as a person would: a replay served in Rerun's web viewer, screenshotted in headless Chromium.

Opt-in (``pytest -m browser``): needs Debian's ``chromium`` (``apt install chromium``) and the
``browser`` extra (``pip install -e '.[browser]'``, Playwright driving that Chromium; no browser
download). WebGL runs in software through SwiftShader. Set ``FLEET_SCREENSHOT=path.png`` to keep
the picture (the README's comes from here).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import short_scenario

from fleet.launch.launcher import free_port

pytestmark = [pytest.mark.browser, pytest.mark.process]
CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--disable-quic",
    "--use-gl=angle",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
]
REPLAY = (sys.executable, "-m", "fleet.cli", "replay")


def _map_pixels(png: Path) -> tuple[int, int]:
    """In the map view (left three fifths, below the top bar): pixels far from the dark
    background, and how many of the vessel colours appear among them."""
    from PIL import Image

    img = np.asarray(Image.open(png).convert("RGB")).astype(int)
    h, w, _ = img.shape
    region = img[int(0.08 * h) : int(0.95 * h), int(0.14 * w) : int(0.62 * w)]
    background = np.median(region.reshape(-1, 3), axis=0)
    lit = np.abs(region - background).sum(axis=-1) > 90
    from recordings.replay import PALETTE

    seen = 0
    for colour in PALETTE[:4]:
        close = np.abs(region - np.array(colour)).sum(axis=-1) < 60
        seen += int(close.sum() > 30)
    return int(lit.sum()), seen


def test_replay_in_the_web_viewer_shows_the_map(tmp_path):
    if not Path(CHROMIUM).exists():
        pytest.skip("no chromium here (Debian: apt install chromium)")
    playwright = pytest.importorskip("playwright.sync_api", reason="pip install -e '.[browser]'")
    recording = os.environ.get("FLEET_REPLAY_MCAP")
    if recording is None:
        scenario = short_scenario(tmp_path, "crossing-milliampere", 120.0)
        subprocess.run(
            [sys.executable, "-m", "fleet.cli", "up", str(scenario), "--out", str(tmp_path / "up"), "--quiet"],
            capture_output=True,
            timeout=600,
        )
        recording = str(tmp_path / "up" / "run.mcap")
    web, grpc = free_port(), free_port()
    server = subprocess.Popen(
        [*REPLAY, recording, "--web", "--web-port", str(web), "--grpc-port", str(grpc), "--bind", "127.0.0.1"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    shot = Path(os.environ.get("FLEET_SCREENSHOT", tmp_path / "replay.png"))
    try:
        url = f"http://127.0.0.1:{web}/?url=rerun%2Bhttp://127.0.0.1:{grpc}/proxy"
        with playwright.sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=FLAGS)
            page = browser.new_page(viewport={"width": 1600, "height": 900})
            deadline = time.monotonic() + 120
            while True:
                try:
                    page.goto(url, timeout=10_000)
                    break
                except playwright.Error:
                    if time.monotonic() > deadline:
                        raise
                    time.sleep(0.5)
            # poll the picture until it shows the map and has stopped changing (two shots alike)
            previous = None
            while time.monotonic() < deadline:
                page.screenshot(path=str(shot))
                counts = _map_pixels(shot)
                if counts[0] > 5000 and counts[1] >= 3 and counts == previous:
                    break
                previous = counts
                page.wait_for_timeout(500)  # the poll interval, not a wait for something to happen
            browser.close()
    finally:
        server.terminate()
        server.wait(timeout=20)
    lit, seen = _map_pixels(shot)
    assert lit > 5000 and seen >= 3, f"map view looks blank: {lit} lit pixels, {seen} vessel colours ({shot})"

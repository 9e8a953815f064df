"""Looked at as a person would: a replay served in Rerun's web viewer, screenshotted in headless Chromium.

The picture must show the vessels on the map and the time series over the whole run, from the
run's start (where the viewer address puts the time cursor) to its end.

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
from recordings.replay import web_viewer_url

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


def _distance_plot_fit(png: Path, recording: str) -> tuple[float, float]:
    """How well the black 'smallest distance' curve in the top-right plot matches the run's
    smallest-distance series drawn over the whole run, against the same series drawn over only
    its last half (what a view zoomed on the end would show): RMS pixel residuals of a linear
    fit of the curve's height to each (whole run, last half). The plot's x extent is read off
    the red d_min line, which spans every instant of the run."""
    from PIL import Image

    from recordings import replay as rp

    img = np.asarray(Image.open(png).convert("RGB")).astype(int)
    h, w, _ = img.shape
    top, bottom, left = int(0.07 * h), int(0.33 * h), int(0.60 * w)
    region = img[top:bottom, left:]
    red = (region[..., 0] > 180) & (region[..., 1] < 80) & (region[..., 2] < 80)
    cols = np.nonzero(red.any(axis=0))[0]
    x0, x1 = cols.min(), cols.max()
    black = region.sum(axis=-1) < 200
    legend = (slice(int(0.75 * region.shape[0]), None), slice(x0, x0 + int(0.06 * w)))
    black[legend] = False  # the legend's text sits in the plot's lower left
    xs, ys = [], []
    for x in range(x0 + 2, x1 - 2):
        rows = np.nonzero(black[:, x])[0]
        if rows.size:
            xs.append(x)
            ys.append(rows.mean())
    xs, ys = np.array(xs, dtype=float), np.array(ys)
    t, d = rp.min_distance_series(rp.load(recording))
    frac = (xs - x0) / (x1 - x0)

    def rms(t_from: float) -> float:
        model = np.interp(t_from + frac * (t[-1] - t_from), t, d)
        a = np.vstack([model, np.ones_like(model)]).T
        coef, *_ = np.linalg.lstsq(a, ys, rcond=None)
        return float(np.sqrt(np.mean((a @ coef - ys) ** 2)))

    assert xs.size > 0.8 * (x1 - x0), f"the distance curve covers {xs.size} of {x1 - x0} columns ({png})"
    return rms(t[0]), rms(t[0] + (t[-1] - t[0]) / 2)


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
        url = web_viewer_url("127.0.0.1", web, f"rerun+http://127.0.0.1:{grpc}/proxy")  # what --web prints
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
                if counts[0] > 3000 and counts[1] >= 3 and counts == previous:
                    break
                previous = counts
                page.wait_for_timeout(500)  # the poll interval, not a wait for something to happen
            browser.close()
    finally:
        server.terminate()
        server.wait(timeout=20)
    lit, seen = _map_pixels(shot)
    # the cursor is at t = 0: hulls, circles and goals, no trails yet
    assert lit > 3000 and seen >= 3, f"map view looks blank: {lit} lit pixels, {seen} vessel colours ({shot})"
    whole, last_half = _distance_plot_fit(shot, recording)
    # the curve is the whole run's, drawn across the plot's width, not its end zoomed in
    assert whole < 3.0 and last_half > 3 * whole, (whole, last_half, shot)

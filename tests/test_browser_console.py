"""The console in real headless Chromium (Playwright from pip, Debian's /usr/bin/chromium).

One console server for the module; each test opens fresh browser profiles. Screenshots go to docs/.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest
from test_console_harness import CHROMIUM, chromium, running_console, wait_until

from app.service import CellService, ServiceConfig

pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(not CHROMIUM.exists(), reason="Debian chromium (/usr/bin/chromium) is not installed"),
]

DOCS = Path(__file__).resolve().parent.parent / "docs"


@pytest.fixture(scope="module")
def console(tmp_path_factory):
    root = tmp_path_factory.mktemp("console")
    svc = CellService(ServiceConfig(sessions_dir=root / "sessions", checkpoints_dir=root / "checkpoints"))
    with running_console(svc) as (url, vport, viser_console):
        yield {"url": url, "viser_port": vport, "service": svc, "viser": viser_console, "root": root}


@pytest.fixture(scope="module")
def pw():
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        yield p


def _image_stats(png: bytes) -> tuple[float, int]:
    from PIL import Image

    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.float32)
    colours = len(np.unique(img.reshape(-1, 3).astype(np.uint8), axis=0))
    return float(img.std()), colours


def _open(ctx, url):
    page = ctx.new_page()
    page.goto(url)
    wait_until(lambda: page.evaluate("window.ropotter && window.ropotter.last !== null"), 20, what="first telemetry")
    return page


def test_page_loads_and_3d_canvas_renders(console, pw, tmp_path):
    with chromium(pw, tmp_path / "profile") as ctx:
        page = _open(ctx, console["url"] + "/")
        assert page.locator("#conn").inner_text() == "connected"
        frame = page.frame_locator("#viser")
        canvas = frame.locator("canvas").first
        canvas.wait_for(state="visible", timeout=30_000)
        # the viser GUI built by the console is in the frame
        frame.get_by_role("button", name="E-STOP", exact=True).wait_for(timeout=30_000)
        page.wait_for_timeout(1500)  # let WebGL draw a few frames
        shot = canvas.screenshot()
        std, colours = _image_stats(shot)
        assert std > 5 and colours > 20, f"3D canvas looks blank (std {std:.1f}, {colours} colours)"
        DOCS.mkdir(exist_ok=True)
        page.screenshot(path=str(DOCS / "console.png"))
        # unavailable pieces are shown as such on the page, never faked
        unavailable = [c for c in console["service"].component_list() if not c.available]
        text = page.locator("#unavailable").inner_text()
        for c in unavailable:
            assert f"{c.name} unavailable" in text


def test_estop_from_page_and_from_viser_latches(console, pw, tmp_path):
    svc = console["service"]
    with chromium(pw, tmp_path / "profile") as ctx:
        page = _open(ctx, console["url"] + "/")
        page.click("#estop")
        wait_until(lambda: svc.estopped, what="e-stop latched by the page button")
        wait_until(lambda: "LATCHED" in page.locator("#estop").inner_text(), what="page shows latch")
        page.click("#estop-reset")
        wait_until(lambda: not svc.estopped, what="e-stop reset")
        # the viser GUI's e-stop runs its Python callback in the same service
        frame = page.frame_locator("#viser")
        frame.get_by_role("button", name="E-STOP", exact=True).click(timeout=30_000)
        wait_until(lambda: svc.estopped, what="e-stop latched by the viser button")
        assert svc.state_dict()["estop_reason"] == "viser e-stop"
        page.click("#estop-reset")
        wait_until(lambda: not svc.estopped, what="e-stop reset")


def test_two_browsers_see_updates_only_one_controls(console, pw, tmp_path):
    svc = console["service"]
    with chromium(pw, tmp_path / "a") as ca, chromium(pw, tmp_path / "b") as cb:
        pa, pb = _open(ca, console["url"] + "/"), _open(cb, console["url"] + "/")
        pa.click("#ctl-request")
        wait_until(lambda: pa.evaluate("window.ropotter.role") == "operator", what="A controls")
        pb.click("#ctl-request")
        wait_until(lambda: svc.arbiter.status()["pending"] is not None, what="B pending")
        assert pb.evaluate("window.ropotter.role") == "watching"
        # B's commands are refused with a reason on B's page; e-stop from B works for everyone
        pb.click("#clay-reset")
        wait_until(lambda: "watching" in pb.locator("#message").inner_text(), what="B refused")
        pb.click("#estop")
        wait_until(lambda: "LATCHED" in pa.locator("#estop").inner_text(), what="A sees B's e-stop")
        wait_until(lambda: "LATCHED" in pb.locator("#estop").inner_text(), what="B sees it too")
        pb.click("#estop-reset")  # watcher may not reset
        wait_until(lambda: "watching" in pb.locator("#message").inner_text(), what="B reset refused")
        assert svc.estopped
        # A hands over explicitly
        pa.click("#estop-reset")
        wait_until(lambda: not svc.estopped, what="A reset")
        pa.locator("#ctl-grant").wait_for(state="visible")
        pa.click("#ctl-grant")
        wait_until(lambda: pb.evaluate("window.ropotter.role") == "operator", what="B controls")
        wait_until(lambda: pa.evaluate("window.ropotter.role") == "watching", what="A watches")
        pb.click("#ctl-release")
        wait_until(lambda: svc.arbiter.status()["operator"] is None, what="released")

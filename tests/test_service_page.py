"""The service's page in a real headless Chromium (Debian's, driven by Playwright): pick an episode, watch frames
arrive, ask, see the chosen views, where they look and the answer; the token travels in the login cookie."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

pytest.importorskip("fastapi", reason="the [serve] extra is not installed")
import httpx  # noqa: E402

from chat_server import ChatServer, completion  # noqa: E402
from omnieqa.answer import load_answerer  # noqa: E402
from omnieqa.models import load_model  # noqa: E402
from omnieqa.service import ServeConfig, Service, create_app  # noqa: E402
from service_helpers import ThreadServer, frame_bytes, wait_encoded  # noqa: E402

CHROMIUM = Path(os.environ.get("OMNIEQA_CHROMIUM", "/usr/bin/chromium"))
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
         "--disable-component-update", "--disable-sync", "--no-first-run"]


def _browser_or_skip():
    missing = None
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        missing = "the playwright package is not installed (the [serve] extra)"
    if missing is None and not CHROMIUM.exists():
        missing = f"{CHROMIUM} not found (`make test` installs Debian's chromium when it runs as root)"
    if missing:
        if os.environ.get("CI"):
            pytest.fail(f"CI must run the browser test: {missing}")
        pytest.skip(missing)
    return sync_playwright


def test_page_streams_asks_and_shows_views(tiny_blip2, tmp_path):
    sync_playwright = _browser_or_skip()
    frames = frame_bytes(4)
    auth = {"Authorization": "Bearer page-token"}
    with ChatServer([(200, completion("A red sofa by the window."), 0)]) as chat:
        service = Service(ServeConfig(model=f"blip2:local:{tiny_blip2}", cache=tmp_path / "cache"),
                          model=load_model(f"blip2:local:{tiny_blip2}", device="cpu"),
                          answerer=load_answerer("openai:test-vlm", base_url=chat.url))
        with ThreadServer(create_app(service, token="page-token")) as server, \
                httpx.Client(base_url=server.url, headers=auth, timeout=30) as client, sync_playwright() as pw:
            for data in frames[:3]:
                client.post("/episodes/walk/frames", files={"image": ("f.png", data, "image/png")})
            wait_encoded(client, "walk", 3)
            browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=FLAGS, headless=True)
            try:
                page = browser.new_page(viewport={"width": 1280, "height": 900})
                page.goto(f"{server.url}/?token=page-token")  # sets the cookie, then the page loads
                page.wait_for_selector("#episode option[value=walk]", state="attached")
                page.wait_for_function("document.querySelectorAll('#frames figure.encoded').length === 3")
                # a frame streamed in while the page is open shows up, then turns encoded
                client.post("/episodes/walk/frames", files={"image": ("f.png", frames[3], "image/png")})
                page.wait_for_function("document.querySelectorAll('#frames figure').length === 4")
                wait_encoded(client, "walk", 4)
                page.wait_for_function("document.querySelectorAll('#frames figure.encoded').length === 4")
                page.fill("#question", "Where is the red sofa?")
                page.fill("#k", "3")
                page.click("#ask-button")
                page.wait_for_selector("#answer:not([hidden])")
                page.wait_for_function("[...document.querySelectorAll('.card img')].every(i => i.complete && "
                                       "i.naturalWidth > 0) && document.querySelectorAll('.card').length === 3")
                shown = page.eval_on_selector_all(".card b", "els => els.map(e => e.textContent)")
                answer = page.text_content("#answer")
                used = page.text_content("#used")
                sizes = page.eval_on_selector_all(".card img", "els => els.map(e => [e.naturalWidth, e.naturalHeight])")
                page.screenshot(path=str(tmp_path / "page.png"), full_page=True)
                page.fill("#k", "40")
                page.click("#select-button")
                page.wait_for_selector("#error:not([hidden])")
                error = page.text_content("#error")
            finally:
                browser.close()
            expected = client.post("/episodes/walk/select", json={"question": "Where is the red sofa?", "k": 3}).json()
    if os.environ.get("OMNIEQA_SCREENSHOT"):
        shutil.copy(tmp_path / "page.png", os.environ["OMNIEQA_SCREENSHOT"])
    assert shown == [row["view"] for row in expected["selected"]]
    assert "A red sofa by the window." in answer and "openai:test-vlm" in answer
    assert "4 frames" in used
    assert sizes[0] == [64, 64] and sizes[1] == [512, 256]  # the view at answer resolution; its 360 footprint
    assert "k=40 but episode walk has only 24 candidate views" in error

"""The viewer in a real browser: Debian's Chromium, headless, on SwiftShader's WebGL2, driven by selenium
through ``/usr/bin/chromedriver`` (never a browser download). :func:`load` opens a page, waits until it
says ``READY``, and returns the screenshot, what ``window.gsrecon`` holds, the console and every URL the
page requested (from Chromium's performance log). selenium is a test dependency (``pip install
'gsrecon[test]'``)."""

from __future__ import annotations

import dataclasses
import io
import json
import shutil
import time

import numpy as np

from gsrecon.core.errors import InputDataError

CHROMIUM = "/usr/bin/chromium"
CHROMEDRIVER = "/usr/bin/chromedriver"
INSTALL = "apt-get install -y chromium chromium-driver"
VIEWPORT = (1280, 720)
FLAGS = ("--headless", "--no-sandbox", "--enable-unsafe-swiftshader", "--window-size=1280,720",
         "--disable-gpu-sandbox", "--disable-dev-shm-usage", "--hide-scrollbars")


def missing() -> str | None:
    """Why the browser cannot run here (None: it can)."""
    for path in (CHROMIUM, CHROMEDRIVER):
        if shutil.which(path) is None:
            return f"{path} not found: {INSTALL}"
    try:
        import selenium  # noqa: F401
    except ImportError:
        return "selenium not installed: pip install 'gsrecon[test]'"
    return None


@dataclasses.dataclass
class PageLoad:
    title: str
    seconds: float
    image: np.ndarray          # [H, W, 3] uint8 screenshot
    state: dict                # window.gsrecon without its objects (probes, canvas)
    console: list[dict]        # the browser's console entries (level, message)
    urls: list[str]            # every URL the page requested
    picked: list               # what a click shows at each probe, then at the window's corner (2, 2)
    without_buildings: np.ndarray | None = None   # the same view with the buildings hidden


def _driver(logs: bool = True):
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for f in FLAGS:
        opts.add_argument(f)
    if logs:
        opts.set_capability("goog:loggingPrefs", {"browser": "ALL", "performance": "ALL"})
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)
    # the page's viewport itself 1280x720 (the window size alone leaves room for a window frame)
    driver.execute_cdp_cmd("Emulation.setDeviceMetricsOverride",
                           {"width": VIEWPORT[0], "height": VIEWPORT[1], "deviceScaleFactor": 1, "mobile": False})
    return driver


def _wait_ready(driver, timeout_s: float) -> str:
    t0 = time.perf_counter()
    title = driver.title
    while time.perf_counter() - t0 < timeout_s and title != "READY" and not title.startswith("ERROR"):
        time.sleep(0.5)
        title = driver.title
    return title


def load(url: str, timeout_s: float = 180.0) -> PageLoad:
    """Open ``url``, wait for ``document.title == 'READY'`` (or ``ERROR...``), take a screenshot, ask the
    page what a click at each roof probe would show, and take the same view with the buildings hidden."""
    why = missing()
    if why:
        raise InputDataError(why)
    from PIL import Image

    driver = _driver(logs=True)
    try:
        t0 = time.perf_counter()
        driver.get(url)
        title = _wait_ready(driver, timeout_s)
        seconds = time.perf_counter() - t0
        image = np.asarray(Image.open(io.BytesIO(driver.get_screenshot_as_png())).convert("RGB"))
        state = driver.execute_script(
            "return window.gsrecon ? {probes: window.gsrecon.probes, canvas: window.gsrecon.canvas, "
            "panel: window.gsrecon.panel} : null") or {}
        picked = driver.execute_script(
            "const g = window.gsrecon; if (!g) return [];"
            "return g.probes.map((p) => g.pickAt(p.x, p.y)).concat([g.pickAt(2, 2)]);")
        without = None
        if state:
            driver.execute_async_script("const done = arguments[arguments.length - 1];"
                                        "window.gsrecon.showBuildings(false).then(done);")
            without = np.asarray(Image.open(io.BytesIO(driver.get_screenshot_as_png())).convert("RGB"))
        console = [{"level": e["level"], "message": e["message"]} for e in driver.get_log("browser")]
        urls = []
        for entry in driver.get_log("performance"):
            msg = json.loads(entry["message"])["message"]
            if msg.get("method") == "Network.requestWillBeSent":
                urls.append(msg["params"]["request"]["url"])
        return PageLoad(title, seconds, image, state, console, urls, picked, without)
    finally:
        driver.quit()


@dataclasses.dataclass
class DocumentLoad:
    images: list[tuple[str, bool]]   # every <img>: its URL, whether it decoded
    console: list[dict]
    urls: list[str]
    image: np.ndarray                # the first screen
    sections: dict[str, np.ndarray]  # a screenshot with each asked-for element scrolled to the top


def load_document(url: str, *, scroll_to: tuple[str, ...] = (), timeout_s: float = 60.0) -> DocumentLoad:
    """Open a plain page (the report, from ``file://``), wait until it and its images are loaded, and take a
    screenshot of its first screen and of each element id of ``scroll_to`` scrolled to the top."""
    why = missing()
    if why:
        raise InputDataError(why)
    from PIL import Image

    driver = _driver(logs=True)
    try:
        driver.get(url)
        t0 = time.perf_counter()
        js = "return document.readyState === 'complete' && [...document.images].every((i) => i.complete);"
        while not driver.execute_script(js) and time.perf_counter() - t0 < timeout_s:
            time.sleep(0.2)
        images = [tuple(x) for x in driver.execute_script(
            "return [...document.images].map((i) => [i.src, i.complete && i.naturalWidth > 0]);")]

        def shot():
            return np.asarray(Image.open(io.BytesIO(driver.get_screenshot_as_png())).convert("RGB"))

        first = shot()
        sections = {}
        for element in scroll_to:
            driver.execute_script("document.getElementById(arguments[0]).scrollIntoView();", element)
            sections[element] = shot()
        console = [{"level": e["level"], "message": e["message"]} for e in driver.get_log("browser")]
        urls = [json.loads(e["message"])["message"]["params"]["request"]["url"]
                for e in driver.get_log("performance")
                if json.loads(e["message"])["message"].get("method") == "Network.requestWillBeSent"]
        return DocumentLoad(images, console, urls, first, sections)
    finally:
        driver.quit()

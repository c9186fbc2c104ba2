"""The built companion site (``make docs``) in a real headless browser: Debian's Chromium, driven
by Selenium through Debian's ChromeDriver. Every page opens, every figure image on it loads, no
link inside the site is broken, and the landing page's screenshot is saved (committed under
docs/). Run by ``make docs`` after the build, not by ``make test``: it needs the built site and
the browser, neither of which the unit stage has."""

from __future__ import annotations

import functools
import http.server
import shutil
import threading
import urllib.error
import urllib.parse
import urllib.request
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SITE = ROOT / "build" / "site"
SCREENSHOT = ROOT / "docs" / "site_landing.png"
CHROMIUM, CHROMEDRIVER = shutil.which("chromium") or "/usr/bin/chromium", shutil.which("chromedriver") or "/usr/bin/chromedriver"


@pytest.fixture(scope="module")
def server():
    if not (SITE / "index.html").is_file():
        pytest.fail(f"no built site at {SITE}: run make docs (tools/build_site.py) first")
    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(SITE))
    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    handler.log_message = lambda *a, **k: None
    threading.Thread(target=httpd.serve_forever, daemon=True).start()
    yield f"http://127.0.0.1:{httpd.server_address[1]}"
    httpd.shutdown()


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    if not Path(CHROMIUM).exists() or not Path(CHROMEDRIVER).exists():
        pytest.fail("Debian's chromium and chromium-driver are needed: apt-get install chromium chromium-driver")
    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    # headless, as root, and nothing that reaches outside the machine (its network is closed)
    for flag in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--window-size=1280,900", f"--user-data-dir={tmp_path_factory.mktemp('chromium')}"):
        opts.add_argument(flag)
    driver = webdriver.Chrome(options=opts, service=Service(CHROMEDRIVER))
    driver.set_page_load_timeout(60)
    driver.set_script_timeout(60)
    yield driver
    driver.quit()


_WAIT_FOR_IMAGES = """
const done = arguments[arguments.length - 1];
const imgs = Array.from(document.images);
imgs.forEach(i => { i.loading = "eager"; });
Promise.all(imgs.map(i => i.complete ? null : new Promise(r => { i.onload = i.onerror = r; })))
  .then(() => done(imgs.map(i => [i.currentSrc || i.src, i.complete && i.naturalWidth > 0])));
"""


def _pages() -> list[str]:
    return sorted(p.relative_to(SITE).as_posix() for p in SITE.rglob("*.html")
                  if not p.relative_to(SITE).as_posix().startswith(("assets/", "search/")) and p.name != "404.html")


def _status(url: str) -> int:
    try:
        with urllib.request.urlopen(url, timeout=10) as r:
            return r.status
    except urllib.error.HTTPError as err:
        return err.code


def test_every_page_loads_its_figures_and_links(server, browser):
    pages = _pages()
    assert {"index.html", "figures.html", "docs/usage.html", "docs/tutorials/01_loop_integrator_vs_network.html",
            "docs/tutorials/02_campaign_and_training.html", "results/medium/claims.html"} <= set(pages), pages
    broken, missing_images, checked = [], [], {}
    n_images = 0
    for page in pages:
        browser.get(f"{server}/{page}")
        # every <img> loads (lazy ones too: made eager and waited for) and decodes to a picture
        # (naturalWidth 0: broken)
        images = browser.execute_async_script(_WAIT_FOR_IMAGES)
        n_images += len(images)
        missing_images += [(page, src) for src, ok in images if not ok]
        hrefs = browser.execute_script("return Array.from(document.querySelectorAll('a[href]')).map(a => a.href);")
        for href in hrefs:
            u = urllib.parse.urlsplit(href)
            if not href.startswith(server) or u.path in checked:
                continue
            checked[u.path] = _status(f"{server}{u.path}")
            if checked[u.path] != 200:
                broken.append((page, href, checked[u.path]))
    assert not missing_images, missing_images[:10]
    assert not broken, broken[:10]
    assert n_images >= 15, f"only {n_images} images on the site's pages"  # the figures page has every figure


def test_landing_page_screenshot(server, browser):
    browser.get(f"{server}/index.html")
    assert "aocompanion" in browser.title
    SCREENSHOT.parent.mkdir(parents=True, exist_ok=True)
    assert browser.save_screenshot(str(SCREENSHOT))
    assert SCREENSHOT.stat().st_size > 20_000

"""The documentation site, built as ``make docs`` builds it and looked at in a real browser.

The site is built into a temporary folder with warnings as errors and without running any
notebook (the user guide shows the executed copies under ``docs/notebooks/``), served on
127.0.0.1 and opened in headless Chromium: the system's ``chromium`` (Debian package), driven
by playwright; playwright's own browser download is never used.  On the index, the user-guide
pages and a results page every image must load, no console error may appear and every link
inside the site must answer 200, with its ``#anchor`` present on the target page.

Without Chromium the browser test fails and says how to install it (``make test`` installs it
when run as root), unless ``BEHAVIORZOO_NO_BROWSER=1`` is set.
"""

from __future__ import annotations

import http.server
import os
import re
import shutil
import subprocess
import sys
import threading
import urllib.error
import urllib.request
from functools import partial
from html.parser import HTMLParser
from pathlib import Path
from urllib.parse import urldefrag, urljoin, urlparse

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
sys.path.insert(0, str(DOCS))

from execute_notebooks import SOURCES, stale_copies  # noqa: E402  (docs/ is not a package)

#: The results page opened in the browser (a folder of docs/results/ with a figure).
RESULTS_PAGE = "_generated/results/circular-grid.html"


def test_executed_notebooks_are_current():
    """Every notebook has an executed copy made from its present text (the guide shows it)."""
    problems = stale_copies(sorted(SOURCES.glob("[0-9]*.py")))
    assert not problems, (
        "executed notebook copies out of date (run `make docs-notebooks`):\n" + "\n".join(problems)
    )


def chromium_executable() -> str:
    """The system's Chromium, or a failure that says how to get it."""
    found = shutil.which("chromium") or shutil.which("chromium-browser")
    if found is None:
        if os.environ.get("BEHAVIORZOO_NO_BROWSER") == "1":
            pytest.skip("BEHAVIORZOO_NO_BROWSER=1: the browser test is skipped")
        pytest.fail(
            "the docs browser test needs the system's Chromium: `apt-get install chromium` "
            "(Debian; `make test` does it when run as root), or set BEHAVIORZOO_NO_BROWSER=1 "
            "to skip this test"
        )
    # Debian's /usr/bin/chromium is a shell wrapper around this binary; playwright talks to
    # the browser over inherited pipes, which the binary itself is sure to keep.
    binary = Path("/usr/lib/chromium/chromium")
    return str(binary) if binary.is_file() else found


class _Links(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.hrefs: list[str] = []
        self.ids: set[str] = set()

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        if tag == "a" and attrs.get("href"):
            self.hrefs.append(attrs["href"])
        if attrs.get("id"):
            self.ids.add(attrs["id"])


def parse(html: str) -> _Links:
    links = _Links()
    links.feed(html)
    return links


def fetch(url: str) -> tuple[int, str]:
    try:
        with urllib.request.urlopen(url, timeout=30) as response:
            return response.status, response.read().decode("utf-8", "replace")
    except urllib.error.HTTPError as error:
        return error.code, ""


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    """The built site, served over HTTP on an ephemeral port: yields its base URL."""
    out = tmp_path_factory.mktemp("docs")
    html = out / "html"
    build = subprocess.run(
        [sys.executable, "-m", "sphinx", "-b", "html", "-W", "--keep-going", "-q"]
        + ["-d", str(out / "doctrees"), str(DOCS), str(html)],
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert build.returncode == 0, build.stdout[-3000:] + build.stderr[-5000:]

    class Quiet(http.server.SimpleHTTPRequestHandler):
        def log_message(self, *args):
            pass

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), partial(Quiet, directory=str(html)))
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}/"
    finally:
        server.shutdown()
        server.server_close()
        thread.join(timeout=10)


def guide_pages(base: str) -> list[str]:
    """The notebook pages the user guide's index links to."""
    status, html = fetch(base + "guide/index.html")
    assert status == 200
    pages = sorted(
        {
            urldefrag(urljoin(base + "guide/index.html", h))[0]
            for h in parse(html).hrefs
            if "/notebooks/" in urljoin(base + "guide/index.html", h)
        }
    )
    assert pages, "the user guide links to no notebook page"
    return pages


def check_internal_links(base: str, page_url: str, html: str, cache: dict) -> list[str]:
    """Links of ``html`` (a page at ``page_url``) into the site that do not resolve;
    ``cache`` maps a fetched URL to its status and the ids of its elements."""
    broken = []
    for href in parse(html).hrefs:
        target = urljoin(page_url, href)
        if not target.startswith(base) or urlparse(target).scheme not in ("http", "https"):
            continue
        url, fragment = urldefrag(target)
        if url not in cache:
            status, body = fetch(url)
            cache[url] = status, parse(body).ids if url.endswith(".html") else set()
        status, ids = cache[url]
        if status != 200:
            broken.append(f"{href} -> HTTP {status}")
        elif fragment and url.endswith(".html") and fragment not in ids:
            broken.append(f"{href} -> no element with id {fragment!r}")
    return broken


@pytest.mark.slow
def test_site_pages_in_chromium(site):
    executable = chromium_executable()
    from playwright.sync_api import sync_playwright

    pages = [site + "index.html", *guide_pages(site), site + RESULTS_PAGE]
    problems: list[str] = []
    images_seen: dict[str, int] = {}
    fetched: dict[str, tuple[int, set[str]]] = {}
    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(
            executable_path=executable, headless=True, args=["--no-sandbox"]
        )
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 1000})
            errors: list[str] = []
            page.on(
                "console",
                lambda msg: errors.append(f"console: {msg.text}") if msg.type == "error" else None,
            )
            page.on("pageerror", lambda exc: errors.append(f"page error: {exc}"))
            page.on(
                "response",
                lambda r: errors.append(f"HTTP {r.status}: {r.url}") if r.status >= 400 else None,
            )
            for url in pages:
                errors.clear()
                response = page.goto(url, wait_until="load")
                assert response is not None and response.status == 200, url
                # Images below the fold may wait for a scroll; make every one load now.
                page.evaluate("document.querySelectorAll('img').forEach(i => i.loading = 'eager')")
                page.wait_for_function(
                    "Array.from(document.images).every(i => i.complete)", timeout=30_000
                )
                images = page.evaluate(
                    "Array.from(document.images).map(i => [i.currentSrc, i.naturalWidth])"
                )
                images_seen[url] = len(images)
                problems += [f"{url}: image did not load: {src}" for src, w in images if w == 0]
                problems += [f"{url}: {e}" for e in errors]
                broken = check_internal_links(site, url, page.content(), fetched)
                problems += [f"{url}: broken link {b}" for b in broken]
        finally:
            browser.close()
    assert not problems, "\n".join(problems)
    # The pages that show figures do show them (a page whose figures vanished fails here).
    assert images_seen[site + RESULTS_PAGE] >= 1
    assert any(images_seen[p] >= 1 for p in guide_pages(site)), images_seen


@pytest.mark.slow
def test_results_pages_cover_every_run_folder(site):
    """One results page per folder of docs/results/, each with the folder's results table."""
    for folder in sorted(p for p in (DOCS / "results").iterdir() if p.is_dir()):
        status, html = fetch(site + f"_generated/results/{folder.name}.html")
        assert status == 200, folder.name
        if (folder / "results.csv").exists():
            header = (folder / "results.csv").read_text(encoding="utf-8").splitlines()[0]
            first_column = header.split(",")[0].replace("_", " ")
            assert re.search(rf"<th[^>]*>\s*(<p>)?{re.escape(first_column)}", html), folder.name

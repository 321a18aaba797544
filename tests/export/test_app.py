"""The FiftyOne App served by `mpi-data view`, opened in headless Chromium (Debian's `chromium`, driven by
Playwright; Playwright's own browser download is not used): the grid's counts, one sample's three slices and their
boxes, and the tag filter on `rejected`.

The App runs in its own process group on a free loopback port and is stopped after the tests; every request the
page makes to anywhere but 127.0.0.1 (the App asks for web fonts) is refused. The picture of the App in
docs/dataset.md is this test's screenshot: `MPI_DATA_SCREENSHOT=docs/img/fiftyone-app.png` writes it there too.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import psutil
import pytest

from tests.export.conftest import NAME, parquet_rows

pytestmark = pytest.mark.xdist_group("fiftyone")
ROOT = Path(__file__).resolve().parents[2]
CHROMIUM = "/usr/bin/chromium"
START_S = 240  # the export is done; FiftyOne's import, its database and its App server start in this
WAIT_S = 60_000  # ms, for one thing the page must show


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="session")
def app(exported, synth, fiftyone_env):
    """`mpi-data view OUT` on the exported build: (process, url), stopped with its process group at the end."""
    out, _ = exported
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "cli", "view", str(out), "--name", NAME, "--root", str(synth.root),
                             "--port", str(port)], cwd=ROOT, env={**os.environ, **fiftyone_env},
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True)
    lines: list[str] = []
    found = threading.Event()

    def read():
        for line in proc.stderr:
            lines.append(line)
            if "http://" in line:
                found.set()

    threading.Thread(target=read, daemon=True).start()
    try:
        if not found.wait(START_S):
            pytest.fail(f"mpi-data view printed no address in {START_S} s: {''.join(lines)[-2000:]}")
        url = re.search(r"http://\S+", next(line for line in lines if "http://" in line)).group(0)
        yield proc, url, port
    finally:
        try:
            os.killpg(proc.pid, signal.SIGTERM)
            proc.wait(30)
        except ProcessLookupError:
            pass
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)


@pytest.fixture(scope="session")
def chromium():
    if not Path(CHROMIUM).is_file():
        message = ("the browser test needs Debian's chromium package (`make setup` installs it where this user may "
                   "install Debian packages: apt-get install chromium)")
        if os.environ.get("CI"):
            pytest.fail(message)
        pytest.skip(message)
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=["--no-sandbox"])
        yield browser
        browser.close()


def count(page) -> int:
    """The number the grid shows above the samples ("1,699 samples")."""
    text = page.locator("[data-cy=entry-counts]").inner_text(timeout=WAIT_S)
    return int(re.match(r"\s*([\d,]+)", text).group(1).replace(",", ""))


def wait_count(page, expected: int, timeout_s: float = 60) -> int:
    deadline = time.monotonic() + timeout_s
    while (n := count(page)) != expected and time.monotonic() < deadline:
        time.sleep(0.5)
    return n


def modal_value(modal, field: str) -> str:
    """A field's value in the open sample's sidebar (a label field shows its name and its count)."""
    kind = "field-container" if field == "ground_truth" else "entry"
    return modal.locator(f'[data-cy="sidebar-{kind}-{field}"]').first.inner_text(timeout=WAIT_S)


def test_the_app_shows_the_build_its_slices_boxes_and_rejects(app, chromium, exported, fo, tmp_path):
    proc, url, port = app
    out, result = exported
    rows = parquet_rows(out)
    # the App listens on the loopback address only
    listening = {c.laddr.ip for p in [psutil.Process(proc.pid), *psutil.Process(proc.pid).children(recursive=True)]
                 for c in p.net_connections("tcp") if c.status == psutil.CONN_LISTEN and c.laddr.port == port}
    assert listening == {"127.0.0.1"}
    page = chromium.new_page(viewport={"width": 1400, "height": 900})
    outside: list[str] = []

    def refuse(route):
        outside.append(route.request.url)
        route.abort()

    page.route(re.compile(r"^(?!http://127\.0\.0\.1[:/])"), refuse)
    page.goto(url, timeout=WAIT_S)
    # the grid: every slice of every group (3 per sample) and the frames of the rejects
    reject_frames = len(fo.load_dataset(NAME).select_group_slices().match_tags("rejected"))
    assert wait_count(page, 3 * len(rows) + reject_frames) == 3 * len(rows) + reject_frames
    dismiss = page.get_by_text("Dismiss")  # FiftyOne's own advertisement
    if dismiss.count():
        dismiss.first.click()

    # one sample: its three slices, each with the boxes the build stores for that frame
    page.locator("[data-cy=fo-grid] [data-cy=looker]").first.click()
    modal = page.locator("[data-cy=modal]")
    carousel = modal.locator("[data-cy=group-carousel] [data-cy=looker]")
    carousel.first.wait_for(timeout=WAIT_S)
    assert carousel.count() == 3
    seen = {}
    for i in range(3):
        carousel.nth(i).locator("canvas").first.click()
        deadline = time.monotonic() + 30
        while (slot := modal_value(modal, "group.name")) in seen and time.monotonic() < deadline:
            time.sleep(0.3)
        sample_id = modal_value(modal, "sample_id")
        boxes = int(modal_value(modal, "ground_truth").split()[-1])
        seen[slot] = (sample_id, boxes)
    assert sorted(seen) == sorted(["init", "trans", "final"])
    (sample_id,) = {sid for sid, _ in seen.values()}
    assert {slot: n for slot, (_, n) in seen.items()} == {s: len(rows[sample_id][s]["boxes"]) for s in seen}
    screenshot = tmp_path / "fiftyone-app.png"
    page.screenshot(path=str(screenshot))
    if os.environ.get("MPI_DATA_SCREENSHOT"):
        shutil.copyfile(screenshot, os.environ["MPI_DATA_SCREENSHOT"])
    page.mouse.click(8, 892)  # outside the sample: closes it
    page.locator("#modal.modalon").wait_for(state="detached", timeout=WAIT_S)

    # the tag filter: the rejects (groups, in the grid's slice), then everything but them: the build's samples
    page.locator("[data-cy=sidebar-field-arrow-enabled-tags]").first.click()
    page.get_by_placeholder(re.compile("filter by sample tag")).click(timeout=WAIT_S)
    page.keyboard.type("rejected")
    page.get_by_text("rejected", exact=True).last.wait_for(timeout=WAIT_S)
    page.keyboard.press("Enter")
    assert wait_count(page, result.rejected_groups) == result.rejected_groups > 0
    page.get_by_text("Show samples with tags").click()
    page.get_by_text("Omit samples with tags").click()
    assert wait_count(page, len(rows)) == len(rows)
    assert all("fonts.googleapis" in u for u in outside), outside  # nothing else was asked of the outside
    page.close()

"""The service's page in a real headless browser (Debian's chromium + chromedriver, driven over
the WebDriver HTTP protocol with urllib): upload a query and drop an image, then check the
rendered matches against /query. Skipped only where chromium is not installed outside CI; in
CI (CI=true) a missing browser fails."""

from __future__ import annotations

import base64
import json
import os
import shutil
import subprocess
import time
import urllib.request
from pathlib import Path

import pytest

from mrnetvlad.cli.main import main
from mrnetvlad.client import Client
from tests.maps_fixtures import Server, free_port, tiny_checkpoint, write_place_images

pytest.importorskip("fastapi")
ELEMENT = "element-6066-11e4-a52e-4f735466cecf"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--disable-dev-shm-usage", "--window-size=1100,800"]


def _browser() -> tuple[str, str]:
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    driver = shutil.which("chromedriver")
    if chromium and driver:
        return chromium, driver
    message = "chromium and chromedriver are needed (apt-get install chromium chromium-driver; .ci/run does)"
    if os.environ.get("CI") == "true":
        pytest.fail(message)
    pytest.skip(message)


class WebDriver:
    """The few WebDriver commands the test needs, over HTTP."""

    def __init__(self, driver: str, chromium: str, profile: Path) -> None:
        self.port = free_port()
        self.proc = subprocess.Popen([driver, f"--port={self.port}"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        self.base = f"http://127.0.0.1:{self.port}"
        deadline = time.monotonic() + 30
        while True:
            try:
                if self._call("GET", "/status")["value"].get("ready"):
                    break
            except OSError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError("chromedriver did not start")
            time.sleep(0.2)
        caps = {"browserName": "chrome", "goog:chromeOptions": {
            "binary": chromium, "args": [*CHROMIUM_ARGS, f"--user-data-dir={profile}"]}}
        self.session = self._call("POST", "/session", {"capabilities": {"alwaysMatch": caps}})["value"]["sessionId"]

    def _call(self, method: str, path: str, body: dict | None = None) -> dict:
        data = None if body is None else json.dumps(body).encode()
        req = urllib.request.Request(self.base + path, data=data, method=method,
                                     headers={"Content-Type": "application/json"})
        with urllib.request.urlopen(req, timeout=60) as r:
            return json.loads(r.read())

    def cmd(self, method: str, path: str, body: dict | None = None):
        return self._call(method, f"/session/{self.session}{path}", body)["value"]

    def find(self, css: str) -> list[str]:
        return [e[ELEMENT] for e in self.cmd("POST", "/elements", {"using": "css selector", "value": css})]

    def texts(self, css: str) -> list[str]:
        return [self.cmd("GET", f"/element/{e}/text") for e in self.find(css)]

    def run(self, script: str, *args):
        return self.cmd("POST", "/execute/sync", {"script": script, "args": list(args)})

    def wait_for(self, css: str, count: int, timeout: float = 60) -> None:
        deadline = time.monotonic() + timeout
        while len(self.find(css)) < count:
            if time.monotonic() > deadline:
                raise AssertionError(f"page: no {count} '{css}' elements after {timeout} s")
            time.sleep(0.2)

    def close(self) -> None:
        try:
            self.cmd("DELETE", "")
        finally:
            self.proc.terminate()
            self.proc.wait(timeout=10)


DROP = """
const [name, done] = [arguments[0], arguments[arguments.length - 1]];
fetch('/image/' + name).then(r => r.blob()).then(b => {
  const dt = new DataTransfer();
  dt.items.add(new File([b], 'dropped.png', {type: 'image/png'}));
  document.getElementById('drop').dispatchEvent(new DragEvent('drop', {dataTransfer: dt, bubbles: true}));
  done(true);
});
"""


def test_page_upload_and_drop_render_the_matches(tmp_path: Path) -> None:
    chromium, driver = _browser()
    refs = write_place_images(tmp_path / "refs", 8, seed=41)
    query = write_place_images(tmp_path / "q", 1, seed=42, prefix="query")[0]
    ckpt = tiny_checkpoint(tmp_path / "tiny.pth", refs)
    m_dir = tmp_path / "map"
    assert main(["map", "build", str(tmp_path / "refs"), "--out", str(m_dir), "--checkpoint", str(ckpt),
                 "--resize", "64x48", "--threshold", "0.99"]) == 0
    with Server(m_dir) as server:
        expected = Client(server.url).query([query], top_k=5)["queries"][0]
        wd = WebDriver(driver, chromium, tmp_path / "profile")
        try:
            wd.cmd("POST", "/url", {"url": server.url + "/"})
            wd.cmd("POST", f"/element/{wd.find('#file')[0]}/value", {"text": str(query)})
            wd.wait_for(".match", 5)
            assert wd.texts(".query-name") == ["query000.png"]
            assert wd.texts(".match-name") == [m["name"] for m in expected["matches"]]
            assert wd.texts(".match-sim") == [f"{m['similarity']:.4f}" for m in expected["matches"]]
            assert wd.run("return document.querySelector('.accepted').dataset.accepted") == json.dumps(expected["accepted"])
            wd.wait_for(".match img", 5)
            deadline = time.monotonic() + 30
            while not wd.run("return Array.from(document.querySelectorAll('.match img')).every(i => i.complete)"):
                assert time.monotonic() < deadline, "thumbnails did not load"
                time.sleep(0.2)
            widths = wd.run("return Array.from(document.querySelectorAll('.match img')).map(i => i.naturalWidth)")
            assert widths == [64] * 5  # thumbnails served from the map's image root
            png = base64.b64decode(wd.cmd("GET", "/screenshot"))
            assert png[:8] == b"\x89PNG\r\n\x1a\n"
            (tmp_path / "page.png").write_bytes(png)
            # dropping a map image: it finds itself first, accepted
            wd.cmd("POST", "/execute/async", {"script": DROP, "args": ["006.png"]})
            deadline = time.monotonic() + 60
            while wd.texts(".query-name") != ["dropped.png"]:
                assert time.monotonic() < deadline, "the drop was not rendered"
                time.sleep(0.2)
            wd.wait_for(".match", 5)
            assert wd.texts(".match-name")[0] == "006.png"
            assert wd.run("return document.querySelector('.accepted').dataset.accepted") == "true"
        finally:
            wd.close()

"""perloc serve: a real server process over HTTP, every bad input, and the page in Chromium."""

from __future__ import annotations

import io
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest
from PIL import Image

from tests.conftest import fv128_copy, textured_photos


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """``perloc serve`` in its own process."""

    def __init__(self, model: Path, *extra: str) -> None:
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        workers = [] if "--workers" in extra else ["--workers", "1"]
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "perloc.cli", "serve", str(model), "--port", str(self.port),
             *workers, *extra], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(self.proc.stderr.read())
            try:
                urllib.request.urlopen(self.url + "/static/app.css", timeout=2).read()
                return
            except OSError:
                time.sleep(0.2)
        raise RuntimeError("perloc serve did not start")

    def stop(self) -> int:
        self.proc.send_signal(signal.SIGINT)
        return self.proc.wait(30)


def request(url: str, data: bytes | None = None, headers: dict | None = None
            ) -> tuple[int, bytes, str]:
    req = urllib.request.Request(url, data=data, headers=headers or {})
    try:
        with urllib.request.urlopen(req, timeout=120) as r:
            return r.status, r.read(), r.headers.get("Content-Type", "")
    except urllib.error.HTTPError as e:
        return e.code, e.read(), e.headers.get("Content-Type", "")


def upload(url: str, content: bytes, filename: str = "photo.jpg",
           ctype: str = "image/jpeg", token: str | None = None, query: str = ""
           ) -> tuple[int, dict]:
    boundary = "perloc-test-boundary"
    body = (f"--{boundary}\r\nContent-Disposition: form-data; name=\"image\"; "
            f"filename=\"{filename}\"\r\nContent-Type: {ctype}\r\n\r\n").encode() + content + \
        f"\r\n--{boundary}--\r\n".encode()
    headers = {"Content-Type": f"multipart/form-data; boundary={boundary}"}
    if token:
        headers["Authorization"] = f"Bearer {token}"
    status, data, _ = request(url + "/api/localize" + query, body, headers)
    return status, json.loads(data)


@pytest.fixture(scope="module")
def model(fv128_source):
    return fv128_copy(fv128_source, "serve")


@pytest.fixture(scope="module")
def photo(city_dataset) -> Path:
    return textured_photos(sorted((city_dataset.parent / "city" / "queries").glob("*.jpg")))[0]


@pytest.fixture(scope="module")
def server(model):
    s = Server(model, "--max-upload-mb", "1", "--max-pixels", "4000000")
    yield s
    assert s.stop() == 0


def test_the_api_answers_as_perloc_localize_does(server, model, photo, capsys):
    from perloc.cli import main

    status, body, _ = request(server.url + "/api/health")
    assert status == 200 and json.loads(body)["status"] == "ok"
    info = json.loads(request(server.url + "/api/model")[1])
    assert info["encoding"] == "fv128" and info["images"] > 100 and info["area"]["north"] > 0
    schema = json.loads(request(server.url + "/openapi.json")[1])
    assert "/api/localize" in schema["paths"]
    status, answer = upload(server.url, photo.read_bytes(), photo.name)
    assert status == 200
    assert {"verdict", "lat", "lng", "heading", "probability", "top", "timings"} <= set(answer)
    assert len(answer["top"]) == 10 and answer["top"][0]["image"]
    assert {"features", "shortlist", "verification", "decode", "total"} <= set(answer["timings"])
    assert main(["localize", str(model), str(photo), "--json"]) == 0
    cli = json.loads(capsys.readouterr().out)[0]
    for key in ("verdict", "lat", "lng", "heading", "best_view", "position_source"):
        assert answer[key] == pytest.approx(cli[key]) if isinstance(cli[key], float) \
            else answer[key] == cli[key], key
    status, thumb, ctype = request(server.url + f"/api/thumbnail/{answer['top'][0]['index']}")
    assert status == 200 and ctype == "image/jpeg" and thumb[:2] == b"\xff\xd8"
    # a position prior, as --near takes it; a bad one is a 400 naming it
    lat, lng = info["area"]["south"], info["area"]["west"]
    status, near = upload(server.url, photo.read_bytes(), photo.name,
                          query=f"?near={lat},{lng},40")
    assert status == 200 and near["evidence"]["prior_radius"] == 40.0
    status, bad = upload(server.url, photo.read_bytes(), photo.name, query="?near=1,2")
    assert status == 400 and bad["error"].startswith("near 1,2")


def _png(width: int, height: int) -> bytes:
    buf = io.BytesIO()
    Image.new("L", (width, height)).save(buf, "PNG")  # compresses to almost nothing
    return buf.getvalue()


def test_every_bad_input_gets_a_4xx_in_plain_words(server, photo):
    jpeg = photo.read_bytes()
    cases = {
        "empty": (b"", "image/jpeg", 400, "empty"),
        "text": (b"hello, not an image", "text/plain", 415, "not an image"),
        "truncated": (jpeg[: len(jpeg) // 2], "image/jpeg", 400, "truncated"),
        "bomb": (_png(3000, 3000), "image/png", 413, "9 MP"),  # 9 MP in a few kB
        "too big": (os.urandom(1_200_000), "image/jpeg", 413, "over the server's limit"),
    }
    for name, (content, ctype, code, words) in cases.items():
        status, body = upload(server.url, content, f"{name}.jpg", ctype)
        assert status == code and words in body["error"], (name, body)
        assert "Traceback" not in json.dumps(body)
    status, body, _ = request(server.url + "/api/localize", b'{"image": 1}',
                              {"Content-Type": "application/json"})
    assert 400 <= status < 500 and "error" in json.loads(body)
    for path in ("/static/../server.py", "/static/%2e%2e/server.py",
                 "/static/..%2fserver.py", "/api/thumbnail/..%2f..%2fmanifest.json",
                 "/api/thumbnail/-1", "/api/thumbnail/999999"):
        assert request(server.url + path)[0] in (404, 422), path
    assert upload(server.url, jpeg, photo.name)[0] == 200  # still serving


def test_token_and_an_open_address(model, photo):
    secured = Server(model, "--token", "s3cret")
    try:
        assert upload(secured.url, photo.read_bytes())[0] == 401
        assert upload(secured.url, photo.read_bytes(), token="s3cret")[0] == 200
        assert request(secured.url + "/api/health?token=s3cret")[0] == 200
    finally:
        assert secured.stop() == 0
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "perloc.cli", "serve", str(model),
                             "--host", "0.0.0.0", "--port", str(port), "--workers", "1"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        warning = proc.stderr.readline()  # printed before the model loads
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            try:  # up: a signal now is the server's to handle, not the start-up's
                urllib.request.urlopen(f"http://127.0.0.1:{port}/api/health", timeout=2)
                break
            except OSError:
                time.sleep(0.2)
        proc.send_signal(signal.SIGINT)
        assert proc.wait(60) == 0
    finally:
        proc.kill()
    assert "without --token" in warning and "no authentication" in warning


def test_sigterm_lets_the_request_in_flight_finish(model, photo):
    s = Server(model)
    result = {}
    worker = threading.Thread(target=lambda: result.update(r=upload(s.url, photo.read_bytes())))
    worker.start()
    time.sleep(0.3)  # the request is being answered
    s.proc.send_signal(signal.SIGTERM)
    worker.join(60)
    assert s.proc.wait(30) == 0
    assert result["r"][0] == 200


def test_the_page_in_chromium(server, city_dataset):
    from playwright.sync_api import sync_playwright

    # a photo the model places somewhere (the page draws a marker for it)
    photo = next(p for p in sorted((city_dataset.parent / "city" / "queries").glob("*.jpg"))
                 if upload(server.url, p.read_bytes())[1]["lat"] is not None)
    errors = []
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path="/usr/bin/chromium", args=[
            "--no-sandbox", "--disable-gpu", "--disable-background-networking",
            "--disable-component-update", "--disable-sync", "--no-first-run"])
        page = browser.new_page()
        page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(server.url + "/")
        page.wait_for_selector("body[data-map-ready='1']", timeout=30_000)
        assert "FV128 model of" in page.inner_text("#model")
        page.set_input_files("#photos", str(photo))
        page.wait_for_selector("body[data-answers='1']", timeout=60_000)
        assert page.locator(".leaflet-marker-icon").count() == 1
        assert page.locator(".leaflet-overlay-pane path").count() > 3  # streets, circle, arrow
        thumbs = page.locator(".thumbs img")
        assert thumbs.count() == 10
        page.wait_for_function("Array.from(document.querySelectorAll('.thumbs img'))"
                               ".every(i => i.complete && i.naturalWidth > 0)")
        verdict = page.inner_text(".answer .verdict")
        assert "probability" in verdict
        page.locator(".thumbs button").first.click()  # highlights the view on the map
        assert page.locator(".thumbs button.active").count() == 1
        page.set_input_files("#photos", {"name": "notes.txt", "mimeType": "text/plain",
                                         "buffer": b"not a photo"})
        page.wait_for_selector("#errors p", timeout=30_000)
        assert "not an image" in page.inner_text("#errors")
        browser.close()
    assert not [e for e in errors if "status of 415" not in e], errors


def test_two_worker_processes_answer_side_by_side(model, photo):
    from concurrent.futures import ThreadPoolExecutor

    import psutil

    served = Server(model, "--workers", "2")
    try:
        workers = [p for p in psutil.Process(served.proc.pid).children(recursive=True)
                   if "resource_tracker" not in " ".join(p.cmdline())]
        assert len(workers) >= 2
        jpeg = photo.read_bytes()
        with ThreadPoolExecutor(4) as pool:
            answers = list(pool.map(lambda _: upload(served.url, jpeg, photo.name), range(8)))
        assert all(status == 200 for status, _ in answers)
        assert len({(a["lat"], a["lng"], a["verdict"]) for _, a in answers}) == 1
    finally:
        assert served.stop() == 0

"""The live view (``oneshot play --view``): the server serves the page, the picture and the numbers
on 127.0.0.1 only; a taken port is one line before any work; and a real session's page, loaded in
headless Chromium, shows a camera frame and numbers that update."""

from __future__ import annotations

import json
import re
import shutil
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request

import numpy as np
import pytest

from oneshot.errors import InputError

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def _get(url: str) -> tuple[int, str, bytes]:
    try:
        with urllib.request.urlopen(url, timeout=10) as r:
            return r.status, r.headers["Content-Type"], r.read()
    except urllib.error.HTTPError as e:
        return e.code, "", b""


def test_the_server_serves_the_page_the_picture_and_the_numbers_on_loopback():
    import cv2

    from eval.live_view import ViewServer

    view = ViewServer(0)
    try:
        assert view.url.startswith("http://127.0.0.1:") and view.port > 0
        assert view._server.server_address[0] == "127.0.0.1"
        status, kind, body = _get(view.url)
        assert status == 200 and kind.startswith("text/html") and b'id="frame"' in body and b"state.json" in body
        status, kind, body = _get(view.url + "state.json")
        assert status == 200 and json.loads(body)["version"] == 0
        picture = np.zeros((240, 560, 3), np.uint8)
        picture[:, :320] = (0, 0, 255)
        view.state.update(cv2.imencode(".jpg", picture)[1].tobytes(), {"mode": "USE", "pairs": "3 / 64"})
        state = json.loads(_get(view.url + "state.json")[2])
        assert state == {"mode": "USE", "pairs": "3 / 64", "version": 1}
        status, kind, body = _get(view.url + "frame.jpg?v=1")
        got = cv2.imdecode(np.frombuffer(body, np.uint8), cv2.IMREAD_COLOR)
        assert kind == "image/jpeg" and got.shape == (240, 560, 3) and got[:, :300, 2].mean() > 200
        assert _get(view.url + "nothing")[0] == 404
    finally:
        view.close()


def test_a_taken_port_is_one_line_before_any_work(capsys, monkeypatch, tmp_path):
    from eval import game
    from tests.helpers import cli_error

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        with pytest.raises(InputError, match=rf"--view-port {port}: cannot serve on 127.0.0.1:{port}"):
            from eval.live_view import ViewServer

            ViewServer(port)

        def no_work(*a, **k):
            raise AssertionError("play started its work before checking the view's port")

        monkeypatch.setattr(game, "ensure_dataset", no_work)
        line = cli_error(capsys, ["play", "--sim", "--view", "--view-port", str(port), "--out", str(tmp_path / "p")])
        assert f"--view-port {port}: cannot serve" in line
    assert "--view-port 70000: expected 0" in cli_error(
        capsys, ["play", "--sim", "--view", "--view-port", "70000", "--out", str(tmp_path / "p")])


def _dom(url: str) -> dict:
    """The page's numbers after its script ran (``--dump-dom`` with 3 s of virtual time)."""
    html = subprocess.run([CHROMIUM, "--headless=new", "--no-sandbox", "--disable-gpu", "--virtual-time-budget=3000",
                           "--dump-dom", url], capture_output=True, text=True, timeout=60).stdout
    return dict(re.findall(r'<td id="(\w+)">([^<]*)</td>', html))


@pytest.mark.slow
@pytest.mark.skipif(CHROMIUM is None, reason="no chromium (scripts/setup.sh installs it when run as root)")
def test_a_session_s_page_in_headless_chromium_shows_the_frame_and_updating_numbers(tmp_path):
    """``oneshot play --sim --quick --view`` (the pixel stand-in for F, so that the session is
    quick): the page, loaded twice a second apart while the session runs, shows the mode, the pairs
    out of the capacity and a frame index that moved on; its screenshot shows the camera frame and
    the robot beside it."""
    from tests import figcheck

    out, shot = tmp_path / "play", tmp_path / "page.png"
    proc = subprocess.Popen([sys.executable, "-u", "-m", "scripts.cli", "play", "--sim", "--quick", "--extractor", "pixels",
                             "--view", "--pairs", "6", "--use-poses", "6", "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        url = None
        t0 = time.monotonic()
        while url is None and time.monotonic() - t0 < 120:
            line = proc.stdout.readline()
            found = re.search(r"live view at (http://127\.0\.0\.1:\d+/)", line)
            url = found.group(1) if found else url
            assert line or proc.poll() is None, "play ended before serving the view"
        assert url is not None
        deadline = time.monotonic() + 120  # the server is up before F and G load: wait for the session
        while json.loads(_get(url + "state.json")[2])["mode"] is None and time.monotonic() < deadline:
            assert proc.poll() is None, "play ended before its session showed a mode"
            time.sleep(0.2)
        first = _dom(url)
        time.sleep(1.0)
        second = _dom(url)
        subprocess.run([CHROMIUM, "--headless=new", "--no-sandbox", "--disable-gpu", "--window-size=900,760",
                        "--virtual-time-budget=2000", f"--screenshot={shot}", url], capture_output=True, timeout=60)
        rest, _ = proc.communicate(timeout=180)
    finally:
        proc.kill()
    assert proc.returncode == 0, rest[-2000:]
    for dom in (first, second):
        assert dom["mode"] in ("ACQUIRE", "USE") and re.fullmatch(r"\d+ / 64", dom["pairs"]), dom
    assert int(second["frame_index"]) > int(first["frame_index"]) >= 0, (first, second)
    assert float(second["camera_fps"]) > 0 and float(second["view_fps"]) > 0, second
    img = figcheck.check_figure(shot, min_ink=0.05, min_hues=3)
    picture = img[60:300, 12:572]  # the frame | robot picture where the page lays it out
    assert figcheck.differ(picture[:, :320], picture[:, 320:]) and picture.std() > 20
    assert (out / "play.gif").is_file() and (out / "summary.json").is_file()

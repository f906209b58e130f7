"""The live session inspector (/ui) in a real headless Chromium (Playwright
from PyPI driving Debian's chromium), against a real server driven by the
real world evaluator (`adawam-eval`), with two API keys.

Set ADAWAM_INSPECTOR_SCREENSHOTS to a folder to keep the screenshots there
(docs/inspector/ holds the ones docs/inspector.md shows)."""
import json
import os
import pathlib
import socket
import subprocess
import threading
import time
import urllib.error
import urllib.parse
import urllib.request

import numpy as np
import pytest
from playwright.sync_api import sync_playwright

from adawam_client import Client
from conftest import Server, adawam_bin, metric

CHROMIUM = pathlib.Path("/usr/bin/chromium")
KEY_A = "inspector-alice-0123456789"
KEY_B = "inspector-bobby-0123456789"
# As the machine's probe starts it: without the background-networking
# flags, Chromium keeps trying hosts this closed network refuses.
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]


@pytest.fixture(scope="module")
def server():
    s = Server("--inspector-dream-every", "1", "--inspector-steps", "64", "--inspector-events", "4",
               env={"ADAWAM_API_KEYS": f"alice:{KEY_A},bob:{KEY_B}"})
    yield s
    s.stop()


@pytest.fixture(scope="module")
def evaluator(server, tmp_path_factory):
    """The world evaluator, as alice, for as long as the module's tests run
    (it is stopped at the end). Its episode count is far more than the
    module needs: a good policy ends an episode in a few seconds, and alice
    must still have live sessions when the last test looks."""
    out = tmp_path_factory.mktemp("eval")
    proc = subprocess.Popen(
        [str(adawam_bin().with_name("adawam-eval")), "--url", server.http, "--api-key", KEY_A,
         "--episodes", "2000", "--variants", "adaptive", "--concurrency", "2", "--out", str(out)],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    yield proc
    proc.kill()
    proc.wait(timeout=20)


@pytest.fixture(scope="module")
def bobs_session(server):
    """One session of the other key, stepped once."""
    s = Client(server.http, api_key=KEY_B).create_session("put the red cube in the basket")
    rng = np.random.default_rng(1)
    s.act({c: rng.integers(0, 256, (64, 64, 3), dtype=np.uint8) for c in ("front", "wrist")}, np.zeros(8))
    yield s.id
    s.close()


def get(server, path, key):
    req = urllib.request.Request(server.http + path, headers={"Authorization": f"Bearer {key}"})
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read())


@pytest.fixture(scope="module")
def browser():
    if not CHROMIUM.exists():
        pytest.fail(f"{CHROMIUM} is missing: bash scripts/system-deps.sh installs Debian's chromium")
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        yield b
        b.close()


def open_page(browser, server, key):
    page = browser.new_context(viewport={"width": 1500, "height": 1300}).new_page()
    page.goto(server.http + "/ui")
    page.wait_for_selector("#key-form:not([hidden])")  # the server asked for a key
    page.fill("#key", key)
    page.click("#key-form button")
    return page


def shots():
    d = os.environ.get("ADAWAM_INSPECTOR_SCREENSHOTS")
    return pathlib.Path(d) if d else None


def rows(page):
    return page.eval_on_selector_all("#sessions tbody tr", "rs => rs.map(r => ["
                                     "r.dataset.sessionId, r.children[1].textContent])")


@pytest.fixture
def alices_robot(server):
    """A session of alice's that this test steps from a thread, at about
    10 Hz, until the test ends: unlike the evaluator's, whose episodes end
    within seconds, it lives as long as the page watches it. Every chunk
    reasons and dreams, so the page has subtasks and dreams to show."""
    s = Client(server.http, api_key=KEY_A).create_session("put the red cube in the basket",
                                                         mode="forced:tr=1,vr=1")
    stop = threading.Event()
    errors = []

    def drive():
        rng = np.random.default_rng(4)
        while not stop.is_set():
            try:
                s.act({c: rng.integers(0, 256, (64, 64, 3), dtype=np.uint8) for c in ("front", "wrist")},
                      np.zeros(8))
            except Exception as e:  # reported by the test, not lost in the thread
                errors.append(e)
                return
            stop.wait(0.1)

    t = threading.Thread(target=drive, daemon=True)
    t.start()
    yield s.id, errors
    stop.set()
    t.join(timeout=30)
    s.close()


def test_a_live_session_shows_its_timeline_subtasks_actions_and_dreams(server, evaluator, bobs_session,
                                                                       alices_robot, browser):
    robot, errors = alices_robot
    page = open_page(browser, server, KEY_A)
    row = f"#sessions tr[data-session-id='{robot}']"
    page.wait_for_selector(row, timeout=30000)
    listed = rows(page)
    assert listed and all(tenant == "alice" for _, tenant in listed), listed
    assert bobs_session not in [sid for sid, _ in listed]
    # The evaluator's sessions come and go around the row, which can move
    # while it is clicked: a click that cannot land soon is tried again.
    for attempt in range(5):
        try:
            page.click(row, timeout=5000)
            page.wait_for_function("() => Number(document.querySelector('#timeline').dataset.points) >= 1",
                                   timeout=15000)
            break
        except Exception:
            if attempt == 4:
                raise
    first = int(page.get_attribute("#timeline", "data-points"))
    page.wait_for_function(
        f"() => Number(document.querySelector('#timeline').dataset.points) >= {first + 3}", timeout=30000)
    assert not errors, errors
    assert page.locator("#timeline canvas").count() == 1
    assert page.locator("#actions canvas").count() == 1
    assert page.locator("#subtasks li").count() >= 1
    # Every <VR> chunk is sampled here: a dream and the camera frames load.
    page.wait_for_function(
        "() => [...document.querySelectorAll('#frames img.dream')].some(i => i.complete && i.naturalWidth > 0)",
        timeout=30000)
    loaded = page.eval_on_selector_all(
        "#frames img", "is => is.filter(i => i.complete && i.naturalWidth > 0).map(i => i.className)")
    assert "camera" in loaded and "dream" in loaded
    # ... and the frames that came in the steps after a dream, beside it.
    page.wait_for_function(
        "() => [...document.querySelectorAll('#frames img.came')].some(i => i.complete && i.naturalWidth > 0)",
        timeout=30000)
    # The server view: batches per stage and the load numbers.
    assert page.locator("#server-chart canvas").count() == 1
    assert page.text_content("#server-numbers [data-name='queue'] b") != ""
    if shots():
        shots().mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(shots() / "session.png"), full_page=True)
    page.context.close()


def test_another_keys_sessions_are_not_visible(server, evaluator, bobs_session, browser):
    page = open_page(browser, server, KEY_B)
    page.wait_for_selector(f"#sessions tr[data-session-id='{bobs_session}']", timeout=30000)
    assert [tenant for _, tenant in rows(page)] == ["bob"]
    page.context.close()
    # The API answers another key's session exactly as a missing one.
    deadline = time.monotonic() + 30
    while True:  # between two of alice's episodes the list can be empty
        status, alices = get(server, "/ui/api/sessions", KEY_A)
        if status != 200 or alices or time.monotonic() > deadline:
            break
        time.sleep(0.2)
    assert status == 200 and alices, alices
    theirs = alices[0]["session_id"]
    assert bobs_session not in [s["session_id"] for s in alices]
    for sid in (theirs, "no-such-session"):
        code, body = get(server, f"/ui/api/sessions/{urllib.parse.quote(sid)}/events", KEY_B)
        api_code, api_body = get(server, f"/v1/sessions/{urllib.parse.quote(sid)}", KEY_B)
        assert (code, body["error"]["code"]) == (404, "NOT_FOUND") == (api_code, api_body["error"]["code"])
    # No key: 401, as the API.
    req = urllib.request.Request(server.http + "/ui/api/sessions")
    with pytest.raises(urllib.error.HTTPError) as e:
        urllib.request.urlopen(req, timeout=10)
    assert e.value.code == 401


def exported(server, name):
    """The value of the unlabelled metric `name`, which must be exported."""
    text = server.metrics()
    assert f"\n{name} " in text, f"{name} not exported"
    return metric(text, name + " ")


def test_a_page_that_stops_reading_loses_events_not_memory(server, bobs_session):
    """A page that stops reading is given at most its buffer: the events
    past it are dropped, counted, and the page told how many."""
    robot = Client(server.http, api_key=KEY_B).create_session("put the red cube in the basket",
                                                             mode="forced:tr=0,vr=1")
    rng = np.random.default_rng(2)
    obs = lambda: {c: rng.integers(0, 256, (64, 64, 3), dtype=np.uint8) for c in ("front", "wrist")}
    robot.act(obs(), np.zeros(8))
    before = exported(server, "adawam_inspector_events_dropped_total")
    host, port = urllib.parse.urlsplit(server.http).netloc.split(":")
    sock = socket.socket()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # a slow reader's small window
    sock.connect((host, int(port)))
    sock.settimeout(20)
    sock.sendall((f"GET /ui/api/sessions/{robot.id}/events HTTP/1.1\r\nHost: {host}\r\n"
                  f"Authorization: Bearer {KEY_B}\r\n\r\n").encode())
    got = sock.recv(4096)
    assert got.startswith(b"HTTP/1.1 200"), got[:100]
    assert exported(server, "adawam_inspector_pages") >= 1
    # 60 dreaming steps with 4 camera and 4 dream frames each while the page
    # reads nothing: far more than its 4 events of buffer and the socket's.
    for _ in range(60):
        robot.act(obs(), np.zeros(8))
    received = b""
    deadline = time.monotonic() + 30
    while b"event: dropped" not in received and time.monotonic() < deadline:
        chunk = sock.recv(65536)
        if not chunk:
            break
        received += chunk
    sock.close()
    assert b"event: dropped" in received
    dropped = exported(server, "adawam_inspector_events_dropped_total") - before
    assert dropped >= 1
    robot.close()


def snapshot(server, session_id, key):
    """The first event of a session's stream: its ring."""
    req = urllib.request.Request(f"{server.http}/ui/api/sessions/{session_id}/events",
                                 headers={"Authorization": f"Bearer {key}"})
    with urllib.request.urlopen(req, timeout=10) as r:
        assert r.headers["content-type"].startswith("text/event-stream")
        lines = []
        while True:
            line = r.readline().decode()
            if line in ("\n", ""):
                break
            lines.append(line.rstrip("\n"))
    assert lines[0] == "event: snapshot", lines[:1]
    return json.loads("".join(l[len("data: "):] for l in lines if l.startswith("data: ")))


def test_images_are_kept_only_for_steps_that_dreamed_and_those_after_them(server):
    """A step keeps its camera frames only if it dreamed (sampled) or
    follows a sampled dream: an action-only session's ring holds numbers."""
    c = Client(server.http, api_key=KEY_B)
    rng = np.random.default_rng(3)
    obs = lambda: {cam: rng.integers(0, 256, (64, 64, 3), dtype=np.uint8) for cam in ("front", "wrist")}
    plain = c.create_session("put the red cube in the basket", mode="forced:tr=0,vr=0")
    dreamer = c.create_session("put the red cube in the basket", mode="forced:tr=0,vr=1")
    for _ in range(4):
        plain.act(obs(), np.zeros(8))
        dreamer.act(obs(), np.zeros(8))
    steps = snapshot(server, plain.id, KEY_B)["steps"]
    assert [s["step"] for s in steps] == [0, 1, 2, 3]
    assert all(s["cameras"] == [] and s["dreams"] == [] for s in steps)
    assert not any(s["visual"] for s in steps)
    snap = snapshot(server, dreamer.id, KEY_B)
    assert snap["dream_every"] == 1 and snap["ring_steps"] == 64
    for s in snap["steps"]:
        # Every <VR> chunk is sampled here: each has its dreams and cameras.
        assert s["visual"] and len(s["dreams"]) == 4 and len(s["cameras"]) == 2
        assert all(f["png"].startswith("data:image/png;base64,iVBOR") for f in s["cameras"] + s["dreams"])
        assert sorted({(f["camera"], f["future"]) for f in s["dreams"]}) == [
            ("front", 1), ("front", 2), ("wrist", 1), ("wrist", 2)]
    plain.close()
    dreamer.close()


def test_the_inspector_can_be_turned_off():
    s = Server("--no-inspector")
    try:
        for path in ("/ui", "/ui/assets/app.js", "/ui/api/sessions"):
            with pytest.raises(urllib.error.HTTPError) as e:
                urllib.request.urlopen(s.http + path, timeout=10)
            assert e.value.code == 404, path
        assert exported(s, "adawam_inspector_bytes") == 0
    finally:
        s.stop()

"""The dashboard in a real browser (Playwright + Debian's Chromium, headless, loopback only) against the
real service with a fresh database and a simulated robot streaming to it."""

from __future__ import annotations

import asyncio
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from app.client import RobotClient, rest, stream_frames
from app.simrobot import ensure_map
from tests.app.conftest import ROOT, free_port
from tests.app.helpers import cli, messages

pytestmark = pytest.mark.slow

ARTIFACTS = ROOT / "out" / "test-artifacts"


def _page(browser: Any) -> tuple[Any, list[str]]:
    page = browser.new_page(viewport={"width": 1400, "height": 1000})
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(f"page error: {exc}"))

    def on_console(msg: Any) -> None:
        # A 4xx the page expects (a query for an unknown class) is shown to the user, not a bug; 5xx is.
        if msg.type == "error" and "responded with a status of 4" not in msg.text:
            errors.append(f"console.{msg.type}: {msg.text}")

    page.on("console", on_console)
    return page, errors


def _no_js_errors(errors: list[str]) -> None:
    assert not errors, "the page logged JavaScript errors:\n" + "\n".join(errors)


def test_dashboard_follows_a_live_robot_and_keeps_corrections(
    server_factory: Any, tmp_path: Path, sequence_dir: Path, browser: Any
) -> None:
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    server = server_factory(
        f"sqlite:///{tmp_path / 'db.sqlite'}", SEMMAP_VIEWER="1", SEMMAP_VIEWER_PORT=str(free_port())
    ).start()
    src, hello, frames = messages(sequence_dir)
    ensure_map(server.ws, src)
    page, errors = _page(browser)
    page.goto(server.http + "/")
    page.wait_for_function("document.body.dataset.ready === '1'", timeout=30000)
    assert page.locator("#map-select option").count() == 1
    assert page.locator("#landmarks tbody tr").count() == 0  # the map is stored, nobody has streamed yet

    # The robot streams its patrol, then stays connected until the page has been checked: nothing here races
    # the patrol's length, however slow the machine.
    release = threading.Event()

    def robot() -> None:
        async def go() -> None:
            async with RobotClient(server.ws, "r1", hello) as client:
                await stream_frames(client, frames, rate_hz=20, window=4)
                while not release.is_set():
                    await asyncio.sleep(0.05)

        asyncio.run(go())

    t = threading.Thread(target=robot)
    t.start()
    try:
        # Landmarks appear on a page that loaded with none and was never reloaded: live updates over
        # /api/v1/events.
        page.wait_for_function("document.querySelectorAll('#landmarks tbody tr').length >= 2", timeout=120000)
        page.wait_for_function("document.querySelector('#status [data-k=robots] b').textContent === '1'", timeout=60000)
        page.wait_for_function("document.querySelector('#conn').textContent === 'live'", timeout=60000)
    finally:
        release.set()
        t.join(timeout=600)
    # After the patrol: rows and footprints match the REST API.
    api = rest(server.http, "GET", f"/api/v1/maps/{src.map_name}/landmarks")
    n = len(api)
    page.wait_for_function(f"document.querySelectorAll('#landmarks tbody tr').length === {n}", timeout=20000)
    assert page.locator("#map").get_attribute("data-footprints") == str(n)
    counts = {c: sum(1 for lm in api if lm["class_name"] == c) for c in {lm["class_name"] for lm in api}}
    for cls, k in counts.items():
        label = page.locator(f"#class-filters input[data-class={cls}] ~ b.count")
        assert label.text_content() == str(k)
    # Class filter hides rows and footprints.
    cls = api[0]["class_name"]
    page.locator(f"#class-filters input[data-class={cls}]").uncheck()
    assert page.locator("#landmarks tbody tr").count() == n - counts[cls]
    assert page.locator("#map").get_attribute("data-footprints") == str(n - counts[cls])
    page.locator(f"#class-filters input[data-class={cls}]").check()

    # The 3D view is a tab of the map panel, as large as the 2D map; it loads when first shown and draws
    # into a canvas.
    viewer = rest(server.http, "GET", "/api/v1/viewer")
    assert viewer["enabled"] and not page.locator("#viewer").get_attribute("src")
    panel = page.locator("#map-panel").bounding_box()
    page.click("#tab-3d")
    page.wait_for_function("document.querySelector('#viewer').getAttribute('src')?.startsWith('/viewer/?token=')")
    assert page.locator("#map").is_hidden()
    page.frame_locator("#viewer").locator("canvas").first.wait_for(timeout=60000)
    pane = page.locator("#viewer").bounding_box()
    assert pane["height"] >= 0.85 * panel["height"] and pane["width"] >= 0.95 * panel["width"], (pane, panel)
    assert pane["y"] + pane["height"] <= 1000, "the 3D view reaches below the fold"
    page.wait_for_timeout(1500)
    page.screenshot(path=str(ARTIFACTS / "dashboard-3d.png"))
    page.click("#tab-2d")
    assert page.locator("#map").is_visible() and page.locator("#viewer-pane").is_hidden()
    v = browser.new_page(viewport={"width": 1200, "height": 800})
    v.goto(server.http + viewer["url"])  # the 3D view, through the service
    v.locator("canvas").first.wait_for(timeout=60000)
    v.wait_for_timeout(6000)
    v.screenshot(path=str(ARTIFACTS / "viewer-3d.png"))
    v.close()

    # Click a landmark (on the map) and see its details.
    target = api[-1]
    page.locator(f"#landmarks tbody tr[data-id='{target['id']}']").click()
    page.wait_for_function(f"document.querySelector('#details-title').textContent.includes('#{target['id']}')")
    assert page.locator("#history li").count() >= 1
    # ... and the 3D view highlights it (PUT /api/v1/viewer/focus).
    deadline = time.monotonic() + 60
    while rest(server.http, "GET", "/api/v1/viewer")["landmark_id"] != target["id"]:
        assert time.monotonic() < deadline, "the 3D view never highlighted the selected landmark"
        time.sleep(0.1)
    assert rest(server.http, "GET", "/api/v1/viewer")["map_id"] == target["map_id"]
    # ... and by clicking its footprint on the 2D map.
    other = api[0]
    sx, sy = page.evaluate(
        "([x, y]) => window.semmapView.toScreen(x, y)", [other["footprint"]["cx"], other["footprint"]["cy"]]
    )
    page.locator("#map").click(position={"x": sx, "y": sy})
    page.wait_for_function(f"document.querySelector('#details-title').textContent.includes('#{other['id']}')")

    # A correction (to the landmark now selected) persists after a reload.
    target = other
    new_class = "evacuation_box" if target["class_name"] != "evacuation_box" else "bench"
    page.select_option("#relabel", new_class)
    page.click("#btn-relabel")
    page.wait_for_function(
        f"document.querySelector('#details-title').textContent.startsWith('{new_class} #{target['id']}')"
    )
    page.reload()
    page.wait_for_function("document.body.dataset.ready === '1'", timeout=30000)
    row = page.locator(f"#landmarks tbody tr[data-id='{target['id']}']")
    assert new_class in (row.text_content() or "")
    assert rest(server.http, "GET", f"/api/v1/landmarks/{target['id']}")["class_name"] == new_class
    # Notes are an operator's free text: shown as text, never run as HTML.
    hostile = '<img src=x onerror="window.__injected = 1"><b>bold</b>'
    rest(server.http, "PATCH", f"/api/v1/landmarks/{target['id']}", body={"notes": hostile})
    page.reload()  # a fresh page, so the click below never meets the table being redrawn by the PATCH's event
    page.wait_for_function("document.body.dataset.ready === '1'", timeout=30000)
    page.locator(f"#landmarks tbody tr[data-id='{target['id']}']").click()
    page.wait_for_function(
        "(t) => document.querySelector('#details-fields [data-field=notes]')?.textContent === t", arg=hostile
    )
    assert page.locator("#details-fields [data-field=notes] img").count() == 0
    assert page.evaluate("window.__injected === undefined")
    _no_js_errors(errors)
    page.close()


def test_details_show_what_the_robot_saw_and_keys_walk_the_unverified(
    server_factory: Any, tmp_path: Path, sequence_dir: Path, browser: Any
) -> None:
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    server = server_factory(f"sqlite:///{tmp_path / 'db.sqlite'}").start()
    src, hello, frames = messages(sequence_dir)
    ensure_map(server.ws, src)
    page, errors = _page(browser)
    page.goto(server.http + "/")
    page.wait_for_function("document.body.dataset.ready === '1'", timeout=30000)
    release = threading.Event()
    done = threading.Event()

    def robot() -> None:
        async def go() -> None:
            async with RobotClient(server.ws, "r1", hello) as client:
                await stream_frames(client, frames, rate_hz=20, window=4)
                done.set()
                while not release.is_set():
                    await asyncio.sleep(0.05)

        asyncio.run(go())

    t = threading.Thread(target=robot)
    t.start()
    try:
        # A landmark confirmed while the robot streams gets its pictures, in REST and on the page.
        page.wait_for_function("document.querySelectorAll('#landmarks tbody tr').length >= 1", timeout=120000)
        lid = int(page.locator("#landmarks tbody tr").first.get_attribute("data-id") or 0)
        page.locator(f"#landmarks tbody tr[data-id='{lid}']").click()
        page.wait_for_function(f"document.querySelector('#details-title').textContent.includes('#{lid}')")
        page.wait_for_function(
            "[...document.querySelectorAll('#evidence img')].filter((i) => i.complete && i.naturalWidth > 0)"
            ".length >= 1",
            timeout=120000,
        )
        assert not done.is_set() or rest(server.http, "GET", f"/api/v1/landmarks/{lid}/evidence")
        done.wait(600)
    finally:
        release.set()
        t.join(timeout=600)
    crops = rest(server.http, "GET", f"/api/v1/landmarks/{lid}/evidence")
    assert 1 <= len(crops) <= 3
    page.locator(f"#landmarks tbody tr[data-id='{lid}']").click()  # shows the final set
    page.wait_for_function(
        f"[...document.querySelectorAll('#evidence img')].filter((i) => i.complete && i.naturalWidth > 0)"
        f".length === {len(crops)}",
        timeout=30000,
    )
    shown = [int(n) for n in page.eval_on_selector_all("#evidence img", "els => els.map((e) => e.dataset.n)")]
    assert shown == [c["n"] for c in crops]
    # The corrections sit right under the pictures.
    pics, actions = page.locator("#evidence").bounding_box(), page.locator("#btn-verify").bounding_box()
    assert pics is not None and actions is not None and 0 <= actions["y"] - (pics["y"] + pics["height"]) < 40
    page.screenshot(path=str(ARTIFACTS / "dashboard-evidence.png"), full_page=True)

    # v verifies and moves to the next unverified one, n skips one, d deletes (pictures and all).
    api = rest(server.http, "GET", f"/api/v1/maps/{src.map_name}/landmarks")
    assert len(api) >= 3, "the patrol should confirm three landmarks"
    page.wait_for_function(f"document.querySelectorAll('#landmarks tbody tr').length === {len(api)}", timeout=20000)
    walked = [lid]

    def moved_on() -> int:
        page.wait_for_function(
            "(w) => { const s = document.querySelector('#landmarks tbody tr.selected');"
            " return s && !w.includes(Number(s.dataset.id)); }",
            arg=walked,
            timeout=20000,
        )
        now = int(page.locator("#landmarks tbody tr.selected").get_attribute("data-id") or 0)
        page.wait_for_function(f"document.querySelector('#details-title').textContent.includes('#{now}')")
        walked.append(now)
        return now

    page.keyboard.press("v")
    second = moved_on()
    assert rest(server.http, "GET", f"/api/v1/landmarks/{lid}")["verified"] is True
    page.keyboard.press("n")
    third = moved_on()
    assert rest(server.http, "GET", f"/api/v1/landmarks/{second}")["verified"] is False
    page.keyboard.press("d")
    page.wait_for_function(f"!document.querySelector(\"#landmarks tbody tr[data-id='{third}']\")", timeout=20000)
    assert rest(server.http, "GET", f"/api/v1/landmarks/{third}")["state"] == "deleted"
    assert rest(server.http, "GET", f"/api/v1/landmarks/{third}/evidence") == []
    _no_js_errors(errors)
    page.close()


def _seed_building(db_url: str, n: int) -> dict[str, int]:
    """A map with ``n`` confirmed landmarks on a grid (as an import stores them), two bins side by side to
    merge and a long bench to split; returns their ids."""
    from app.db.core import make_engine, prepare, session_factory
    from app.db.models import MapRow
    from app.db.store import EventWrite, persist_events
    from engine.classes import CLASSES
    from engine.footprint import Footprint
    from engine.registration import Registrar
    from engine.registration.landmark import Landmark, LandmarkState

    seen = time.time_ns() - 30_000_000_000  # seen half a minute ago

    def landmark(i: int, cls: str, x: float, y: float, length: float = 0.4) -> Landmark:
        fp = Footprint(x, y, length, 0.4, 0.0)
        return Landmark(i, cls, LandmarkState.CONFIRMED, fp, 0.0, 0.8, (x, y, 0.4), 0.9, 12, 0, seen, seen, 0.8)

    lms = [landmark(i + 1, CLASSES[i % len(CLASSES)], (i % 50) * 1.5, (i // 50) * 1.5) for i in range(n - 3)]
    lms += [landmark(n - 2, "rubbish_bin", -5.0, -5.0), landmark(n - 1, "rubbish_bin", -5.1, -5.0)]
    lms += [landmark(n, "bench", -10.0, -5.0, length=1.8)]
    engine = make_engine(db_url)
    prepare(engine)
    reg = Registrar()
    reg.seed(lms)
    with session_factory(engine).begin() as db:
        row = MapRow(name="big-building")
        db.add(row)
        db.flush()
        writes = [EventWrite("created", lm, "imported", 0, reg.landmark_record(lm.id)) for lm in reg.landmarks()]
        persist_events(db, row.id, None, writes, actor="test")
    engine.dispose()
    return {"bin_a": n - 2, "bin_b": n - 1, "bench": n}


def test_dashboard_holds_a_building_and_takes_corrections_with_notes(
    server_factory: Any, tmp_path: Path, browser: Any
) -> None:
    db = f"sqlite:///{tmp_path / 'db.sqlite'}"
    seeded = _seed_building(db, 2000)
    server = server_factory(db).start()
    by_engine = {lm["engine_id"]: lm["id"] for lm in rest(server.http, "GET", "/api/v1/maps/big-building/landmarks")}
    assert len(by_engine) == 2000
    bin_a, bin_b, bench = (by_engine[seeded[k]] for k in ("bin_a", "bin_b", "bench"))
    page, errors = _page(browser)
    page.goto(server.http + "/")
    page.wait_for_function("document.body.dataset.ready === '1'", timeout=30000)
    paint_ms = page.evaluate("performance.now()")
    print(f"2000 landmarks: dashboard ready {paint_ms:.0f} ms after navigation")
    # One page of rows, not 2,000; the pager walks the rest.
    assert page.locator("#landmarks tbody tr").count() == 100
    assert page.locator("#pager-info").text_content() == "1–100 of 2000"
    page.locator("#pager-next").click()
    assert page.locator("#pager-info").text_content() == "101–200 of 2000"
    assert page.locator("#landmarks tbody tr").count() == 100
    # "seen" is relative, with the absolute time on hover.
    cell = page.locator("#landmarks tbody tr td").nth(5)
    title = cell.get_attribute("title") or ""
    assert (cell.text_content() or "").endswith(" ago") and title.startswith(time.strftime("%Y-%m-%d", time.gmtime()))
    assert "no robot on this map yet" in (page.locator("#robots tbody").text_content() or "")

    # Merge from the UI: select one bin, shift-click the other's row, say why, merge.
    page.locator("#search").fill(str(bin_a))
    page.locator(f"#landmarks tbody tr[data-id='{bin_a}']").click()
    page.wait_for_function(f"document.querySelector('#details-title').textContent.includes('#{bin_a}')")
    page.locator("#search").fill(str(bin_b))
    page.locator(f"#landmarks tbody tr[data-id='{bin_b}']").click(modifiers=["Shift"])
    assert page.locator("#merge-other").input_value() == str(bin_b)
    page.locator("#note").fill("one bin seen twice")
    page.locator("#btn-merge").click()
    page.wait_for_function(f"!document.querySelector(\"#landmarks tbody tr[data-id='{bin_b}']\")", timeout=20000)
    assert rest(server.http, "GET", f"/api/v1/landmarks/{bin_b}")["state"] != "confirmed"
    history = rest(server.http, "GET", f"/api/v1/landmarks/{bin_a}")["history"]
    assert any(h["kind"] == "note" and h["detail"]["note"] == "one bin seen twice" for h in history), history
    page.wait_for_function("document.querySelector('#history').textContent.includes('one bin seen twice')")

    # Split from the UI: the long bench becomes two.
    page.locator("#search").fill(str(bench))
    page.locator(f"#landmarks tbody tr[data-id='{bench}']").click()
    page.wait_for_function(f"document.querySelector('#details-title').textContent.includes('#{bench}')")
    page.locator("#note").fill("two benches end to end")
    page.locator("#btn-split").click()
    page.wait_for_function(f"!document.querySelector(\"#landmarks tbody tr[data-id='{bench}']\")", timeout=20000)
    assert rest(server.http, "GET", f"/api/v1/landmarks/{bench}")["state"] != "confirmed"
    benches = rest(server.http, "GET", "/api/v1/maps/big-building/landmarks?class=bench")
    assert len([b for b in benches if b["footprint"]["cx"] < -8]) == 2
    notes = rest(server.http, "GET", f"/api/v1/landmarks/{bench}")["history"]
    assert any(h["kind"] == "note" and h["detail"]["note"] == "two benches end to end" for h in notes)
    _no_js_errors(errors)
    page.close()


def test_query_box_draws_goal_and_path(server_factory: Any, tmp_path: Path, fixtures: Path, browser: Any) -> None:
    db = f"sqlite:///{tmp_path / 'db.sqlite'}"
    paper = fixtures / "paper-map1"
    r = cli(db, "map", "import", str(paper / "map.yaml"), "--landmarks", str(paper / "semantic_rectangles.yaml"),
            "--name", "paper")  # fmt: skip
    assert r.returncode == 0, r.stderr
    server = server_factory(db).start()
    page, errors = _page(browser)
    page.goto(server.http + "/")
    page.wait_for_function("document.body.dataset.ready === '1'", timeout=30000)
    page.wait_for_function("document.querySelectorAll('#landmarks tbody tr').length === 6")
    sx, sy = page.evaluate("([x, y]) => window.semmapView.toScreen(x, y)", [0.0, 0.0])
    page.locator("#map").click(position={"x": sx, "y": sy})  # free space: the query's start
    page.fill("#query", "nearest extinguisher")
    page.press("#query", "Enter")
    page.wait_for_function("document.querySelector('#map').dataset.goal === '1'", timeout=20000)
    # The goal can be drawn a frame before the answer's text replaces its placeholder ('…'): wait for the text.
    page.wait_for_function("(document.querySelector('#answer').textContent || '').includes('intent')", timeout=20000)
    text = page.locator("#answer").text_content() or ""
    assert "intent nearest" in text and "class fire_extinguisher" in text
    want = rest(server.http, "GET", "/api/v1/maps/paper/query?q=nearest%20extinguisher&x=0&y=0")["landmark"]["id"]
    assert page.locator("#landmarks tbody tr.selected").get_attribute("data-id") == str(want)
    page.fill("#query", "nearest sofa")
    page.press("#query", "Enter")
    page.wait_for_function("document.querySelector('#answer').classList.contains('error')")
    assert "known classes" in (page.locator("#answer").text_content() or "")
    page.screenshot(path=str(ARTIFACTS / "dashboard-query.png"))

    # The map's grid is replaced (imported again through the API): the open page draws the new one.
    before = page.evaluate("window.semmapView.grid()")
    files = {"yaml": ("map.yaml", (paper / "map.yaml").read_bytes()), "image": ("map.pgm", _cropped_pgm(paper))}
    rest(server.http, "POST", "/api/v1/maps/import", files=files, fields={"name": "paper"})
    page.wait_for_function(f"window.semmapView.grid().w !== {before['w']}", timeout=30000)
    _no_js_errors(errors)
    page.close()


def _cropped_pgm(paper: Path) -> bytes:
    """The paper map's image without its last 20 columns (a grid of another size, same origin)."""
    import cv2

    img = cv2.imread(str(paper / "map.pgm"), cv2.IMREAD_UNCHANGED)
    ok, buf = cv2.imencode(".pgm", img[:, :-20])
    assert ok
    return buf.tobytes()


def test_a_map_scoped_key_gets_the_dashboard_without_the_3d_view(
    server_factory: Any, tmp_path: Path, fixtures: Path, browser: Any
) -> None:
    """The 3D view shows every map, so a key limited to one map may not open it; the rest of the dashboard works
    for that key (live, its map, the 2D map fitted after the 3D tab was visited)."""
    db = f"sqlite:///{tmp_path / 'db.sqlite'}"
    paper = fixtures / "paper-map1"
    r = cli(db, "map", "import", str(paper / "map.yaml"), "--landmarks", str(paper / "semantic_rectangles.yaml"),
            "--name", "paper")  # fmt: skip
    assert r.returncode == 0, r.stderr
    server = server_factory(db, SEMMAP_VIEWER="1", SEMMAP_VIEWER_PORT=str(free_port())).start()
    admin = rest(server.http, "POST", "/api/v1/keys", body={"name": "admin", "role": "admin"})["key"]
    scoped = rest(server.http, "POST", "/api/v1/keys", admin, {"name": "ward", "role": "operator", "map_id": 1})
    page, errors = _page(browser)
    page.goto(server.http + "/")
    page.evaluate("(k) => localStorage.setItem('semmap.key', k)", scoped["key"])
    page.reload()
    page.wait_for_function("document.body.dataset.ready === '1'", timeout=30000)
    page.wait_for_function("document.querySelectorAll('#landmarks tbody tr').length === 6")
    page.wait_for_function("document.querySelector('#conn').textContent === 'live'", timeout=60000)
    page.click("#tab-3d")
    assert "not available to this key" in (page.locator("#viewer-off").text_content() or "")
    assert not page.locator("#viewer").get_attribute("src")
    page.set_viewport_size({"width": 1200, "height": 900})  # a resize while the 2D map is hidden
    page.click("#tab-2d")
    sx, sy = page.evaluate("([x, y]) => window.semmapView.toScreen(x, y)", [0.0, 0.0])
    box = page.locator("#map").bounding_box()
    assert 0 < sx < box["width"] and 0 < sy < box["height"], "the 2D map was not fitted again"
    _no_js_errors(errors)
    page.close()


def test_js_errors_fail_the_test_with_a_readable_message(server_factory: Any, tmp_path: Path, browser: Any) -> None:
    """The guard above is real: a page that throws is caught and reported."""
    server = server_factory(f"sqlite:///{tmp_path / 'db.sqlite'}").start()
    page, errors = _page(browser)
    page.goto(server.http + "/")
    page.wait_for_function("document.body.dataset.ready === '1'", timeout=30000)
    page.evaluate("setTimeout(() => { throw new Error('boom from the test') }, 0)")
    page.wait_for_timeout(300)
    with pytest.raises(AssertionError, match="boom from the test"):
        _no_js_errors(errors)
    page.close()


def test_readme_screenshot_is_current() -> None:
    """The README shows frontend/screenshot.png, a copy of the evidence test's screenshot
    (out/test-artifacts/dashboard-evidence.png): the dashboard at the tests' 1400-pixel viewport, whose fixed top bar
    (title and map picker on the left, query box on the right; the live counters between them are left out) matches
    this run's, so a changed layout fails until the screenshot is taken again."""
    import cv2
    import numpy as np

    shot = cv2.imread(str(ROOT / "frontend" / "screenshot.png"))
    assert shot is not None, "frontend/screenshot.png is not a readable image"
    assert shot.shape[1] == 1400 and shot.shape[0] >= 1000 and shot.std() > 20
    fresh = cv2.imread(str(ARTIFACTS / "dashboard-evidence.png"))
    if fresh is None:
        pytest.skip("no fresh screenshot in out/test-artifacts (the evidence test did not run)")
    assert fresh.shape[1] == shot.shape[1]
    cols = np.r_[0:300, 990:1400]
    diff = np.abs(shot[:40][:, cols].astype(np.int16) - fresh[:40][:, cols].astype(np.int16)).mean()
    assert diff < 3.0, f"the dashboard's top bar changed (mean difference {diff:.1f}): copy {ARTIFACTS} again"


def test_operator_draws_a_missed_landmark_and_redraws_a_box(server_factory: Any, tmp_path: Path, browser: Any) -> None:
    db = f"sqlite:///{tmp_path / 'db.sqlite'}"
    _seed_building(db, 12)
    server = server_factory(db).start()
    page, errors = _page(browser)
    page.goto(server.http + "/")
    page.wait_for_function("document.body.dataset.ready === '1'", timeout=30000)
    box = page.locator("#map").bounding_box()

    def drag(x0: float, y0: float, x1: float, y1: float) -> None:  # map metres -> a mouse drag on the canvas
        (a, b), (c, d) = (page.evaluate(f"window.semmapView.toScreen({x}, {y})") for x, y in ((x0, y0), (x1, y1)))
        page.mouse.move(box["x"] + a, box["y"] + b)
        page.mouse.down()
        page.mouse.move(box["x"] + (a + c) / 2, box["y"] + (b + d) / 2)
        page.mouse.move(box["x"] + c, box["y"] + d)
        page.mouse.up()

    before = {lm["id"] for lm in rest(server.http, "GET", "/api/v1/maps/big-building/landmarks")}
    page.locator("#btn-draw").click()
    assert page.locator("#draw-ok").is_disabled()  # nothing drawn yet
    page.locator("#draw-class").select_option("fire_extinguisher")
    assert page.locator("#draw-zmax").input_value() == "0.9"  # the class's usual height
    drag(4.0, 2.0, 4.3, 2.2)
    page.locator("#draw-note").fill("behind the pillar, the robot never saw it")
    page.locator("#draw-ok").click()
    page.wait_for_function("document.querySelector('#details-title').textContent.startsWith('fire_extinguisher')")
    lms = rest(server.http, "GET", "/api/v1/maps/big-building/landmarks")
    (new,) = [lm for lm in lms if lm["id"] not in before]
    fp = new["footprint"]
    assert new["verified"] and new["drawn"] and new["class_name"] == "fire_extinguisher"
    assert fp["cx"] == pytest.approx(4.15, abs=0.05) and fp["cy"] == pytest.approx(2.1, abs=0.05)
    assert fp["length"] == pytest.approx(0.3, abs=0.05) and fp["width"] == pytest.approx(0.2, abs=0.05)
    assert (new["z_min"], new["z_max"]) == (pytest.approx(0.2), pytest.approx(0.9))
    history = rest(server.http, "GET", f"/api/v1/landmarks/{new['id']}")["history"]
    assert [h["kind"] for h in history] == ["added", "note"]
    assert page.locator("#draw-form").is_hidden()

    # The same landmark, its box redrawn a metre further on and taller.
    page.locator("#btn-redraw").click()
    drag(5.0, 2.0, 5.4, 2.3)
    page.locator("#draw-zmax").fill("1.1")
    page.locator("#draw-ok").click()
    page.wait_for_function("document.querySelector('#history').textContent.includes('reshaped')", timeout=20000)
    moved = rest(server.http, "GET", f"/api/v1/landmarks/{new['id']}")
    assert moved["footprint"]["cx"] == pytest.approx(5.2, abs=0.05) and moved["z_max"] == pytest.approx(1.1)
    # Escape gives up a drawing without a request.
    page.locator("#btn-draw").click()
    page.keyboard.press("Escape")
    assert page.locator("#draw-form").is_hidden()
    assert len(rest(server.http, "GET", "/api/v1/maps/big-building/landmarks")) == len(before) + 1
    _no_js_errors(errors)
    page.close()

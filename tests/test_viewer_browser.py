"""`marl-drive view` in a real headless Chromium (the system's, driven by playwright): the
page draws recorded vehicles where the recording puts them, its controls change the frame,
the event timeline jumps to the collision, the episode list shows outcomes and errors.

Real SUMO episodes are recorded first: two egos on a two-lane road with a vehicle stopped on
lane 0 (ego 0 crashes into it, ego 1 reaches its goal), and one where both egos reach it.
"""

from __future__ import annotations

import io
import os
import shutil
import time

import libsumo
import numpy as np
import pytest

import marl_drive
from conftest import KEEP_LANE, road_mission
from marl_drive import replay
from marl_drive.replay.server import make_server, start

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
EGO_RGB, BACKGROUND_RGB = (230, 40, 40), (70, 130, 255)


def _drive(env) -> None:
    env.reset(seed=0)
    while env.agents:
        env.step({a: KEEP_LANE for a in env.agents})
    env.close()


@pytest.fixture(scope="module")
def folder(straight_road, tmp_path_factory):
    folder = tmp_path_factory.mktemp("viewer")
    road = straight_road(2).blocked
    _drive(
        marl_drive.make_env(
            road,
            n_agents=2,
            missions=[road_mission(lane=0), road_mission(lane=1)],
            safety="off",
            episode_steps=300,
            seed=0,
            record=folder,
        )
    )
    _drive(
        marl_drive.make_env(
            road,
            n_agents=2,
            missions=[road_mission(lane=1), road_mission(lane=1, pos=60.0)],
            safety="off",
            episode_steps=300,
            seed=0,
            record=folder,
        )
    )
    (folder / "episode_00002.npz").write_bytes((folder / "episode_00000.npz").read_bytes()[:4000])
    return folder


@pytest.fixture(scope="module")
def browser():
    if CHROMIUM is None:
        if os.environ.get("CI"):
            pytest.fail("Chromium is missing: .ci/run installs it (apt-get install chromium chromium-driver)")
        pytest.skip("no Chromium on this machine (apt-get install chromium)")
    sync_api = pytest.importorskip("playwright.sync_api")
    with sync_api.sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=FLAGS)  # a fresh temporary profile
        yield browser
        browser.close()


def _open(browser, url: str):
    page = browser.new_page(viewport={"width": 1100, "height": 760})
    page.errors = []
    page.on("pageerror", lambda exc: page.errors.append(str(exc)))
    page.goto(url)
    return page


@pytest.fixture(scope="module")
def page(browser, folder):
    server = make_server(folder, port=0)
    start(server)
    page = _open(browser, server.url)
    page.wait_for_function("window.viewer && window.viewer.name === 'episode_00000.npz' && viewer.drawn === 0")
    yield page
    page.close()
    server.shutdown()
    server.server_close()


def _canvas(page) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(page.locator("#view").screenshot())).convert("RGB")).astype(int)


def _screen(page, x: float, y: float) -> tuple[float, float]:
    """Recorded world metres -> canvas pixels, from the page's camera (scale, centre) alone."""
    v = page.evaluate(
        "({...viewer.view, w: document.getElementById('view').width, h: document.getElementById('view').height})"
    )
    return v["w"] / 2 + (x - v["cx"]) * v["scale"], v["h"] / 2 - (y - v["cy"]) * v["scale"]


def _box_colour(page, image, rec, t: int, vid: str, along: float = -0.3) -> tuple:
    """The colour the page shows inside vehicle `vid`'s box at frame t, `along` lengths
    ahead of its centre (default: behind it, clear of its label)."""
    v = rec.vehicles(t)
    r = v["ids"].tolist().index(vid)
    ahead = along * v["length"][r]
    x = v["x"][r] + ahead * np.cos(v["heading"][r])
    y = v["y"][r] + ahead * np.sin(v["heading"][r])
    px, py = _screen(page, x, y)
    return tuple(image[int(round(py)), int(round(px))])


def _close(colour, expected, tol: int = 12) -> bool:
    return all(abs(int(c) - e) <= tol for c, e in zip(colour, expected, strict=False))


def _frame(page, t: int) -> None:
    page.eval_on_selector("#scrub", "(e, t) => { e.value = String(t); e.dispatchEvent(new Event('input')); }", t)
    page.wait_for_function(f"viewer.drawn === {t}")


def test_the_canvas_draws_the_recorded_vehicles_and_scrubbing_moves_them(page, folder):
    rec = replay.load(folder / "episode_00000.npz")
    page.select_option("#follow", "1")  # the camera centres on ego 1 at a readable scale
    _frame(page, 20)
    image = _canvas(page)
    assert _close(_box_colour(page, image, rec, 20, "ego_1"), EGO_RGB)
    assert _close(_box_colour(page, image, rec, 20, "ego_0"), EGO_RGB)
    page.select_option("#follow", "-1")  # the camera stays where it is
    before = _screen(page, *rec.ego_xy(1)[20])
    _frame(page, 26)
    image = _canvas(page)
    assert _close(_box_colour(page, image, rec, 26, "ego_1"), EGO_RGB)
    moved = np.hypot(*(np.array(_screen(page, *rec.ego_xy(1)[26])) - before))
    assert moved > 10  # pixels: ego 1 drove on ...
    px, py = before
    assert not _close(tuple(image[int(round(py)), int(round(px))]), EGO_RGB)  # ... and left its old place
    assert "frame 26 / " in page.inner_text("#status")
    assert not page.errors


def test_play_pause_step_speed_and_zoom(page):
    _frame(page, 10)
    page.click("#next")
    page.wait_for_function("viewer.drawn === 11")
    page.click("#prev")
    page.click("#prev")
    page.wait_for_function("viewer.drawn === 9")
    page.select_option("#speed", "4")
    page.click("#play")
    page.wait_for_function("viewer.frame >= 20")
    page.click("#play")  # pause
    paused = page.evaluate("viewer.frame")
    page.wait_for_timeout(300)
    assert page.evaluate("viewer.frame") == paused and not page.evaluate("viewer.playing")
    scale = page.evaluate("viewer.view.scale")
    page.locator("#view").hover()
    page.mouse.wheel(0, -400)
    page.wait_for_function(f"viewer.view.scale > {scale} * 1.2")
    page.click("#fit")
    assert page.evaluate("viewer.view.scale") < scale


def test_clicking_the_collision_on_the_timeline_jumps_there(page, folder):
    meta = replay.summary(folder / "episode_00000.npz")
    crash = next(e["finished_step"] for e in meta["egos"] if e["outcome"] == "collision")
    _frame(page, 0)
    marker = page.locator('#timeline .event[data-event="collision"][data-slot="0"]')
    assert marker.count() == 1 and marker.get_attribute("data-step") == str(crash)
    goal = page.locator('#timeline .event[data-event="reached_goal"][data-slot="1"]')
    assert goal.count() == 1
    marker.click()
    page.wait_for_function(f"viewer.drawn === {crash}")
    assert page.evaluate("viewer.follow") == 0
    assert f"frame {crash} / " in page.inner_text("#status")
    rec = replay.load(folder / "episode_00000.npz")
    image = _canvas(page)
    assert _close(_box_colour(page, image, rec, crash, "ego_0"), EGO_RGB)  # the crashed ego, at the crash
    assert _close(_box_colour(page, image, rec, crash, "blocker", along=0.3), BACKGROUND_RGB)  # and what it hit


def test_the_episode_list_shows_outcomes_and_errors(page):
    items = page.locator("#episodes li")
    assert items.count() == 3
    text = {items.nth(i).get_attribute("data-name"): items.nth(i).inner_text() for i in range(3)}
    assert "1 collision" in text["episode_00000.npz"] and "1 reached_goal" in text["episode_00000.npz"]
    assert "2 reached_goal" in text["episode_00001.npz"]
    assert "truncated or corrupt" in text["episode_00002.npz"]
    page.click('#episodes li[data-name="episode_00001.npz"]')
    page.wait_for_function("viewer.name === 'episode_00001.npz' && viewer.drawn === 0")
    assert page.locator('#timeline .event[data-event="collision"]').count() == 0
    assert page.locator('#timeline .event[data-event="reached_goal"]').count() == 2
    page.evaluate("viewer.load('episode_00002.npz')")
    page.wait_for_function("!document.getElementById('error').hidden")
    assert "truncated or corrupt" in page.inner_text("#error")
    page.click('#episodes li[data-name="episode_00000.npz"]')
    page.wait_for_function("viewer.name === 'episode_00000.npz' && document.getElementById('error').hidden")
    assert not page.errors


def test_the_live_view_shows_a_running_env_moving(browser):
    """An env with view=0 streams to the page: the page's frames carry the positions the env
    had at those times, ego 0 is drawn where it is and moves; scrubbing back works live."""
    env = marl_drive.make_env("merge", n_agents=2, seed=0, view=0)
    try:
        page = _open(browser, env.core.live.url)
        page.wait_for_function("document.getElementById('live-box').hidden === false")  # no episode yet
        env.reset(seed=0)
        page.wait_for_function("viewer.episode && viewer.episode.live && viewer.episode.frames >= 1")
        truth = {}  # SUMO time -> ego 0's box centre, as the env has it
        for _ in range(40):
            env.step({a: KEEP_LANE for a in env.agents})
            truth[round(libsumo.simulation.getTime(), 3)] = complex(env.core.ego.z[0])
            time.sleep(0.04)  # about the pace of `marl-drive run --view`, so frames are not thinned out
        page.wait_for_function("viewer.episode.frames >= 15")
        frames = page.evaluate("""() => { const ep = viewer.episode, out = [];
            for (let t = 0; t < ep.frames; t++) { const v = ep.vehicles(t);
              for (let r = 0; r < v.n; r++)
                if (v.kind[r] === 1 && v.slot[r] === 0) out.push([ep.time(t), v.x[r], v.y[r], v.heading[r]]); }
            return out; }""")
        matched = [(t, x, y) for t, x, y, _ in frames if round(t, 3) in truth]
        assert len(matched) >= 10
        for t, x, y in matched:
            z = truth[round(t, 3)]
            assert abs(x - z.real) < 0.02 and abs(y - z.imag) < 0.02, t
        assert matched[-1][1] - matched[0][1] > 5.0  # it drives on (merge runs along +x)
        page.select_option("#follow", "0")
        last = page.evaluate("viewer.episode.frames - 1")
        page.evaluate(f"viewer.setFrame({last})")
        t, x, y, heading = frames[-1]
        image = _canvas(page)
        px, py = _screen(page, x - 1.5 * np.cos(heading), y - 1.5 * np.sin(heading))  # behind the centre
        assert _close(tuple(image[int(round(py)), int(round(px))]), EGO_RGB)
        _frame(page, 0)  # scrubbing back through what arrived
        assert page.evaluate("viewer.frame") == 0
    finally:
        env.close()
    page.wait_for_function("document.getElementById('live-status').textContent === 'the env has closed'")
    assert not page.errors
    page.close()

"""Recorded episodes (marl_drive.replay): what is written is what the env saw, read back
exactly; bad files are clear errors; the viewer server serves the recordings and its own
files and nothing else. Real SUMO throughout; the browser tests are in test_viewer_browser.py."""

from __future__ import annotations

import http.client
import json
import re
import subprocess
import sys
from pathlib import Path

import libsumo
import numpy as np
import pytest

from conftest import KEEP_LANE, road_mission
from marl_drive import replay
from marl_drive.envs.core import EVENTS, DrivingCore
from marl_drive.replay import schema
from marl_drive.replay.server import bundle, make_server, start


def _centre(vid: str) -> tuple[float, float]:
    """A vehicle's box centre from libsumo itself: half a length behind its front bumper."""
    x, y = libsumo.vehicle.getPosition(vid)
    a = np.radians(90.0 - libsumo.vehicle.getAngle(vid))
    half = 0.5 * libsumo.vehicle.getLength(vid)
    return x - half * np.cos(a), y - half * np.sin(a)


def test_a_recording_holds_what_the_env_saw_each_step(make, straight_road, tmp_path):
    """Two egos on a two-lane road, a vehicle stopped on lane 0: ego 0 crashes into it, ego 1
    reaches its goal. Every frame's vehicles, kinds, slots, rewards and events equal what
    libsumo and the env reported at that step, and the outcomes are in the metadata."""
    env = make(
        straight_road(2).blocked,
        n_agents=2,
        missions=[road_mission(lane=0), road_mission(lane=1)],
        safety="off",
        episode_steps=300,
        seed=0,
        record=tmp_path / "rec",
    )
    obs, _ = env.reset(seed=0)
    seen = []  # per step: {id: (x, y)} from libsumo, rewards, events of the live egos

    def snapshot(rewards=None, infos=None):
        ids = libsumo.vehicle.getIDList()
        seen.append(({v: _centre(v) for v in ids}, rewards or {}, infos or {}))

    snapshot()
    finished = {}
    while env.agents:
        live = list(env.agents)
        # the crashed or arrived ego leaves SUMO in the step itself: read it before it goes
        obs, rewards, terms, truncs, infos = env.step({a: KEEP_LANE for a in live})
        snapshot(rewards, infos)
        for a in live:
            if terms[a] or truncs[a]:
                finished[a] = (len(seen) - 1, {e for e, on in infos[a]["events"].items() if on})
    env.close()
    written = env.core.recorder.written
    assert [p.name for p in written] == ["episode_00000.npz"]
    rec = replay.load(written[0])
    assert rec.frames == len(seen)
    for t, (positions, rewards, infos) in enumerate(seen):
        v = rec.vehicles(t)
        by_id = dict(zip(v["ids"].tolist(), range(v["x"].size), strict=False))
        assert set(positions) <= set(by_id)  # plus the egos SUMO dropped at their last step
        for vid, (x, y) in positions.items():
            r = by_id[vid]
            assert abs(v["x"][r] - x) < 1e-3 and abs(v["y"][r] - y) < 1e-3, (t, vid)
            ego = vid.startswith("ego_")
            assert v["kind"][r] == (schema.EGO if ego else schema.BACKGROUND)
            assert v["slot"][r] == (int(vid[4:]) if ego else -1)
        for a, reward in rewards.items():
            i = int(a[4:])
            assert rec["ego_reward"][t, i] == pytest.approx(reward, abs=1e-5)
            got = {EVENTS[e] for e in np.flatnonzero(rec["ego_events"][t, i])}
            assert got == {e for e, on in infos[a]["events"].items() if on}, (t, a)
            assert rec["ego_action"][t, i, 0] == KEEP_LANE
    assert np.isnan(rec["ego_action"][0]).all()  # frame 0 is the reset: no action yet
    blocker = rec.vehicles(0)
    assert "blocker" in blocker["ids"].tolist()
    meta = rec.meta
    outcome = {e["id"]: e["outcome"] for e in meta["egos"]}
    assert outcome == {"ego_0": "collision", "ego_1": "reached_goal"}
    assert "collision" in finished["ego_0"][1] and "reached_goal" in finished["ego_1"][1]
    assert [e["finished_step"] for e in meta["egos"]] == [finished["ego_0"][0], finished["ego_1"][0]]
    assert meta["outcome"] == {"collision": 1, "reached_goal": 1} and meta["ended"] == "done"
    assert meta["steps"] == rec.frames - 1 and meta["n_agents"] == 2
    # the map: the road's two lanes (400 m), and the mission routes along them
    assert rec["map_lane_width"].size >= 2
    lanes = rec["map_lane_xy"]
    assert lanes[:, 0].max() - lanes[:, 0].min() == pytest.approx(400.0, abs=1.0)
    assert rec["route_offsets"].size == 3
    xy = rec.ego_xy(0)
    assert np.isnan(xy[-1]).all() or xy[-1, 0] < 150.0  # ego 0 never passes the blocker at 150 m


def test_traffic_lights_are_recorded_with_their_states(make, tmp_path):
    env = make("intersection", n_agents=1, episode_steps=40, seed=1, record=tmp_path)
    env.reset(seed=1)
    states = [libsumo.trafficlight.getRedYellowGreenState("centre")]
    while env.agents:
        env.step({a: KEEP_LANE for a in env.agents})
        states.append(libsumo.trafficlight.getRedYellowGreenState("centre"))
    env.close()
    rec = replay.load(env.core.recorder.written[0])
    got = ["".join(map(chr, row)) for row in rec["tl_state"]]
    assert got == states
    n_links = len(states[0])
    assert sorted(rec["map_tl_link"].tolist()) == list(range(n_links))
    assert rec.meta["tls"] == ["centre"]
    # each signal stands at the end of an incoming lane, near the junction (at the origin)
    assert np.hypot(*rec["map_tl_xy"].T).max() < 40.0
    assert rec["map_junction_offsets"].size >= 2


def test_scenes_are_recorded_one_file_per_scene_episode(torchrl_env, tmp_path):
    """Batched TorchRL with 2 scenes and partial resets: each scene's episodes are files of
    their own, in the scene's own coordinates and ids."""
    env = torchrl_env("merge", n_agents=2, num_envs=2, seed=0, episode_steps=15, record=tmp_path)
    td = env.rollout(40, break_when_any_done=False)
    env.close()
    ends = td.get(("next", "done")).squeeze(-1).sum(-1).tolist()  # episode ends per scene (batch, time)
    recs = [replay.load(p) for p in env.core.recorder.written]
    done = [r for r in recs if r.meta["ended"] == "done"]
    assert sorted(r.meta["scene"] for r in done) == sorted([0] * ends[0] + [1] * ends[1]) and min(ends) >= 2
    assert all(sum(r.meta["outcome"].values()) == 2 and schema.UNFINISHED not in r.meta["outcome"] for r in done)
    assert all(r.meta["ended"] == "close" for r in recs if r not in done)
    x0, _, x1, _ = recs[0]["map_bounds"]
    for r in recs:
        assert r["veh_x"].min() >= x0 - 5 and r["veh_x"].max() <= x1 + 5, r.meta["scene"]  # box centres
        assert not any(v.startswith("s1_") or v.startswith("s0_") for v in r["vehicle_ids"].tolist())
        assert (r["veh_kind"] == schema.EGO).sum() > 0


def test_an_env_without_record_is_untouched(make, tmp_path):
    env = make("loop", n_agents=1, seed=0)
    assert type(env.core).step is DrivingCore.step and "step" not in vars(env.core)
    assert getattr(env.core, "recorder", None) is None
    (tmp_path / "file").write_text("x")
    with pytest.raises(ValueError, match=r"is a file; give a folder"):
        make("loop", n_agents=1, seed=0, record=tmp_path / "file")


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A folder with two short recorded loop episodes (made in a subprocess: one SUMO each)."""
    folder = tmp_path_factory.mktemp("recorded")
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "marl_drive.cli",
            "run",
            "loop",
            "--agents",
            "2",
            "--episodes",
            "2",
            "--policy",
            "keep_lane",
            "--record",
            str(folder),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    assert f"recorded 2 episode(s) in {folder}; replay them with: marl-drive view {folder}" in out.stdout
    return folder


def test_bad_files_are_clear_errors(recorded, tmp_path):
    good = (recorded / "episode_00000.npz").read_bytes()
    cases = {"half.npz": good[: len(good) // 2], "noise.npz": bytes(range(256)) * 40, "empty.npz": b""}
    for name, data in cases.items():
        (tmp_path / name).write_bytes(data)
    for name in ("half.npz", "noise.npz"):
        with pytest.raises(replay.ReplayError, match=r"not a readable marl_drive recording \(truncated or corrupt"):
            replay.load(tmp_path / name)
    with pytest.raises(replay.ReplayError, match="the file is empty"):
        replay.load(tmp_path / "empty.npz")
    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    with pytest.raises(replay.ReplayError, match="without a 'meta' entry is not a marl_drive recording"):
        replay.load(tmp_path / "other.npz")
    with np.load(recorded / "episode_00000.npz") as data:
        arrays = dict(data)
    meta = json.loads(str(arrays["meta"]))
    np.savez(tmp_path / "newer.npz", **{**arrays, "meta": np.array(json.dumps({**meta, "version": 99}))})
    with pytest.raises(replay.ReplayError, match="format version 99; this marl_drive reads version 1"):
        replay.load(tmp_path / "newer.npz")
    np.savez(tmp_path / "cut.npz", **{**arrays, "veh_x": arrays["veh_x"][:-5]})
    with pytest.raises(replay.ReplayError, match="inconsistent recording: veh_offsets do not index"):
        replay.load(tmp_path / "cut.npz")
    with pytest.raises(replay.ReplayError, match="no such recording file"):
        replay.load(tmp_path / "missing.npz")


def _get(server, path: str):
    host, port = server.server_address[:2]
    conn = http.client.HTTPConnection(host, port, timeout=30)
    conn.request("GET", path)
    res = conn.getresponse()
    body = res.read()
    conn.close()
    return res.status, res.getheader("Content-Type"), body


def _parse_bundle(body: bytes) -> tuple[dict, dict]:
    assert body[:4] == b"MDRP"
    length = int(np.frombuffer(body[4:8], "<u4")[0])
    header = json.loads(body[8 : 8 + length])
    base = 8 + length
    assert base % 8 == 0
    arrays = {}
    for name, f in header["fields"].items():
        dtype = np.dtype(f["dtype"]).newbyteorder("<")
        count = int(np.prod(f["shape"]))
        arrays[name] = np.frombuffer(body, dtype, count, base + f["offset"]).reshape(f["shape"])
    return header, arrays


def test_the_viewer_server_serves_recordings_and_its_files_only(recorded, tmp_path):
    folder = tmp_path / "view"
    folder.mkdir()
    for name in ("episode_00000.npz", "episode_00001.npz"):
        (folder / name).write_bytes((recorded / name).read_bytes())
    (folder / "broken.npz").write_bytes((recorded / "episode_00000.npz").read_bytes()[:5000])
    (folder / "notes.txt").write_text("not served")
    (tmp_path / "secret.npz").write_bytes((recorded / "episode_00000.npz").read_bytes())
    server = make_server(folder, port=0)
    start(server)
    try:
        assert server.server_address[0] == "127.0.0.1"
        status, kind, body = _get(server, "/")
        assert status == 200 and kind.startswith("text/html") and b"viewer.js" in body
        assert _get(server, "/static/viewer.js")[0] == 200
        status, _, body = _get(server, "/api/episodes")
        listing = {e["name"]: e for e in json.loads(body)["episodes"]}
        assert sorted(listing) == ["broken.npz", "episode_00000.npz", "episode_00001.npz"]
        assert "truncated or corrupt" in listing["broken.npz"]["error"]
        assert (
            listing["episode_00000.npz"]["outcome"] == {"reached_max_steps": 2}
            or sum(listing["episode_00000.npz"]["outcome"].values()) == 2
        )
        status, kind, body = _get(server, "/api/episode/episode_00001.npz")
        assert status == 200 and kind == "application/octet-stream"
        header, arrays = _parse_bundle(body)
        rec = replay.load(folder / "episode_00001.npz")
        assert header["meta"] == rec.meta and header["vehicle_ids"] == rec["vehicle_ids"].tolist()
        for name, a in arrays.items():
            np.testing.assert_array_equal(a, rec[name].astype(a.dtype), err_msg=name)
        status, _, body = _get(server, "/api/episode/broken.npz")
        assert status == 422 and "truncated or corrupt" in json.loads(body)["error"]
        for path in (
            "/../secret.npz",
            "/api/episode/../secret.npz",
            "/api/episode/..%2Fsecret.npz",
            "/api/episode/%2Fetc%2Fpasswd",
            "/api/episode/notes.txt",
            "/static/../server.py",
            "/static/..%2Fserver.py",
            "/etc/passwd",
            "//etc/passwd",
            "/api/episode/",
            "/static/index.html/../../reader.py",
            "/api/live",
        ):
            assert _get(server, path)[0] == 404, path
        host, port = server.server_address[:2]
        conn = http.client.HTTPConnection(host, port, timeout=30)
        conn.request("POST", "/api/episodes", body=b"x")
        assert conn.getresponse().status == 501  # read-only: no other method
        conn.close()
    finally:
        server.shutdown()
        server.server_close()
    assert bundle(folder / "episode_00000.npz")[:4] == b"MDRP"


def test_view_command_errors(tmp_path):
    out = subprocess.run(
        [sys.executable, "-m", "marl_drive.cli", "view", str(tmp_path / "nothing")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 2 and "no such recording file or folder" in out.stderr
    (tmp_path / "a.txt").write_text("x")
    out = subprocess.run(
        [sys.executable, "-m", "marl_drive.cli", "view", str(tmp_path / "a.txt")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 2 and "not a recording (.npz)" in out.stderr


def test_eval_records_each_episode_with_the_outcomes_it_reports(tmp_path):
    from marl_drive.train.cli import evaluate

    out = tmp_path / "eval" / "eval.json"
    assert (
        evaluate(
            [
                "policy=sumo",
                "scenario=merge",
                "env.n_agents=2",
                "episodes=2",
                "record=true",
                "env.overrides.safety=on",
                f"out={out}",
            ]
        )
        == 0
    )
    summary = json.loads(out.read_text())
    _check_video(out.parent / "eval_episode.gif", (640, 360))
    folder = tmp_path / "eval" / "recordings"
    assert summary["recordings"] == str(folder)
    recs = [replay.load(p) for p in sorted(folder.glob("*.npz"))]
    assert len(recs) == 2 and [r.meta["seed"] for r in recs] == [r["episode_seed"] for r in summary["results"]]
    for rec, result in zip(recs, summary["results"], strict=False):
        assert rec.meta["steps"] == result["steps"]
        for ego, agent in zip(rec.meta["egos"], result["agents"], strict=False):
            assert (ego["outcome"] == "reached_goal") == agent["success"]
            assert ego["return"] == pytest.approx(agent["return"], abs=1e-3)


def test_run_with_a_live_view_paces_the_episode_and_serves_it():
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "marl_drive.cli",
            "run",
            "merge",
            "--agents",
            "1",
            "--policy",
            "keep_lane",
            "--view",
            "--port",
            "0",
            "--speed",
            "40",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    assert "live view at http://127.0.0.1:" in out.stdout and "(the episodes run at 40x real time)" in out.stdout
    steps, seconds = (float(v) for v in re.search(r"episode 0: (\d+) steps in ([\d.]+) s", out.stdout).groups())
    assert seconds >= 0.9 * steps * 0.1 / 40  # paced: dt = 0.1 s per step, 40x real time
    bad = subprocess.run(
        [sys.executable, "-m", "marl_drive.cli", "run", "--view", "--speed", "0"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert bad.returncode == 2 and "--speed 0: give a positive factor" in bad.stderr


def _check_video(path, size) -> None:
    """A GIF of `size` whose frames show the egos (the camera follows them) at a readable
    scale: each frame has a patch of ego red at least a few pixels wide."""
    from PIL import Image, ImageSequence

    with Image.open(path) as gif:
        assert gif.size == size
        frames = [np.asarray(f.convert("RGB")).astype(int) for f in ImageSequence.Iterator(gif)]
    assert len(frames) > 10
    for f in frames[:-1]:  # the last may come after the egos left
        red = (abs(f[..., 0] - 230) < 20) & (abs(f[..., 1] - 40) < 20) & (abs(f[..., 2] - 40) < 20)
        assert red.sum() >= 40  # a 5 m x 1.8 m ego at >= 4 px/m covers 20 x 7 pixels


def test_demo_writes_a_video_that_follows_the_egos(tmp_path):
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "marl_drive.cli",
            "demo",
            "merge",
            "--agents",
            "2",
            "--size",
            "480x270",
            "--frame-every",
            "4",
            "--out",
            str(tmp_path / "demo.gif"),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    assert "480x270, the camera following the egos" in out.stdout
    _check_video(tmp_path / "demo.gif", (480, 270))
    bad = subprocess.run(
        [sys.executable, "-m", "marl_drive.cli", "demo", "--size", "big"], capture_output=True, text=True, timeout=120
    )
    assert bad.returncode == 2 and "--size 'big': give WIDTHxHEIGHT" in bad.stderr


@pytest.mark.slow
def test_training_evaluates_in_its_own_process_and_logs_rates_and_a_video(tmp_path):
    """eval.every=1 on two PPO iterations: the first iteration's checkpoint is evaluated in a
    process of its own, beside training (here with actions drawn from the policy,
    eval.deterministic=false); its rates reach the CSV and wandb loggers at the checkpoint's
    frames, its first episode a GIF (also logged to wandb) and recordings."""
    from marl_drive.train import train_from_config
    from test_train_algorithms import fast_config

    cfg = fast_config(
        tmp_path,
        "ppo",
        "env.n_agents=2",
        "logger=default",
        "logger.progress_bar=false",
        "eval.every=1",
        "eval.episodes=1",
        "eval.record=true",
        "eval.deterministic=false",
        "scenario.params.episode_steps=60",
    )
    run = Path(train_from_config(cfg)["run_dir"])
    first = run / "eval" / "iter_000001"
    summary = json.loads((first / "eval.json").read_text())
    assert summary["iteration"] == 1 and summary["frames"] == 16 and summary["episodes"] == 1
    assert summary["deterministic"] is False  # the key reached the evaluation process
    assert not (first / "checkpoint.pt").exists()  # its own link to the checkpoint, removed once loaded
    _check_video(first / "episode.gif", (640, 360))
    rec = replay.load(next((first / "recordings").glob("*.npz")))
    assert rec.meta["steps"] == summary["results"][0]["steps"]
    rows = (run / "csv" / "scalars" / "eval" / "success.csv").read_text().splitlines()
    assert rows[0].split(",") == ["16", str(float(summary["overall"]["success"]))]
    videos = list((run / "wandb").glob("offline-run-*/files/media/videos/eval/*.gif"))
    assert videos, "the evaluation video should be logged to the offline wandb run"


def test_bubble_and_social_vehicles_are_recorded_with_their_kind(make, tmp_path):
    """Each frame's kinds are what the social fleet held at that step: in a bubble's airlock
    (observed), driven by its zoo agent, or placed social agents (driven from the start)."""
    from marl_drive.policies import make_policy

    bubble = {"zone": {"circle": [100.0, 0.0, 30.0]}, "airlock": 15.0, "agent": "keep_lane-v0", "capacity": 10}
    env = make(
        "loop",
        seed=0,
        bubbles=[bubble],
        social_agents=[{"agent": "keep_lane-v0", "count": 1}],
        episode_steps=250,
        record=tmp_path,
    )
    policy = make_policy("keep_lane", env)
    obs, _ = env.reset(seed=0)
    held = [env.social_stats()["vehicles"]]
    while env.agents:
        obs, *_ = env.step(policy(obs))
        held.append(env.social_stats()["vehicles"])
    env.close()
    rec = replay.load(env.core.recorder.written[0])
    kinds = {"driven": schema.SOCIAL, "observed": schema.BUBBLE}
    seen = set()
    for t, now in enumerate(held):
        v = rec.vehicles(t)
        for vid, kind in zip(v["ids"].tolist(), v["kind"].tolist(), strict=False):
            expected = schema.EGO if vid.startswith("ego_") else kinds.get(now.get(vid), schema.BACKGROUND)
            assert kind == expected, (t, vid, now.get(vid))
            seen.add(kind)
    assert seen == {schema.BACKGROUND, schema.EGO, schema.SOCIAL, schema.BUBBLE}


def test_a_failed_write_is_raised_by_the_env_not_lost(make, tmp_path):
    import shutil

    folder = tmp_path / "rec"
    env = make("loop", n_agents=1, seed=0, episode_steps=20, record=folder)
    env.reset(seed=0)
    shutil.rmtree(folder)  # the folder goes away under the recorder
    while env.agents:
        env.step({a: KEEP_LANE for a in env.agents})
    with pytest.raises(OSError, match=r"recording: writing an episode into .*rec failed"):
        env.close()
    env.close()  # closing again is harmless
    assert not libsumo.simulation.isLoaded()

"""API conformance: PettingZoo and Gymnasium checkers, the scenario listing and CLI, the
observation spaces, and agreement of the three views (PettingZoo, Gymnasium, array core).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.utils.passive_env_checker import env_render_passive_checker
from pettingzoo.test import parallel_api_test

import marl_drive
from conftest import BUILTINS, assert_obs_equal, random_policy, run_episode
from marl_drive.constants import JUNCTION_FOE_FIELDS, VECTOR_KINDS
from marl_drive.envs.core import EGO_FIELDS, EVENTS, NEIGHBOR_FIELDS, SIGNAL_FIELDS, WAYPOINT_FIELDS, WAYPOINT_LANES

REPO = Path(__file__).resolve().parents[1]


# ------------------------------------------------------------------------- API checkers


@pytest.mark.parametrize("n_agents", [1, 3])
@pytest.mark.parametrize("name", BUILTINS)
def test_pettingzoo_parallel_api(make, name, n_agents):
    env = make(name, n_agents=n_agents, seed=0)
    parallel_api_test(env, num_cycles=200)


@pytest.mark.parametrize("name", BUILTINS)
def test_gymnasium_check_env(make, name):
    env = make.gym(name, seed=0)
    assert isinstance(env.unwrapped, marl_drive.DrivingEnv)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        # the render check makes and resets a second env while this one is open, which
        # libsumo's one simulation per process rules out: render modes are checked below
        check_env(env.unwrapped, skip_render_check=True)
        for mode in env.unwrapped.metadata["render_modes"]:
            env = make.gym(name, seed=0, render_mode=mode)  # closes the previous one first
            env.reset(seed=0)
            env_render_passive_checker(env.unwrapped)
    # the observation Boxes are unbounded on purpose (and a scene render has no frame rate);
    # anything else the checker says is a defect
    other = [str(w.message) for w in caught if "infinity" not in str(w.message) and "render_fps" not in str(w.message)]
    assert not other, other


def test_gymnasium_registration_and_one_episode(make):
    assert "marl_drive/Driving-v0" in gymnasium.registry
    env = make.gym("merge", seed=0, safety="on")
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    for _ in range(1000):
        obs, reward, terminated, truncated, info = env.step(0)
        assert env.observation_space.contains(obs)
        assert not (terminated and truncated)
        if terminated or truncated:
            break
    assert terminated and info["events"]["reached_goal"]


# ---------------------------------------------------------------- scenario listing and CLI


def test_scenario_names():
    names = marl_drive.scenarios.names()
    assert names == sorted(names)
    assert set(names) == {"loop", "intersection", "intersection_unsignalised", "roundabout", "merge"}
    for name in names:
        assert marl_drive.scenarios.info(name).description


def _check_listing(stdout: str) -> None:
    lines = [line for line in stdout.splitlines() if line.strip()]
    assert len(lines) == len(BUILTINS), stdout
    for name, line in zip(BUILTINS, lines, strict=True):
        assert line.split()[0] == name, line
        assert marl_drive.scenarios.info(name).description in line, line


def _cli_env() -> dict:
    return {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")]))}


def test_cli_lists_scenarios():
    done = subprocess.run(
        [sys.executable, "-m", "marl_drive.cli", "scenarios"],
        cwd=REPO,
        env=_cli_env(),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    _check_listing(done.stdout)


def test_console_script_lists_scenarios():
    script = shutil.which(
        "marl-drive", path=os.pathsep.join([str(Path(sys.executable).parent), os.environ.get("PATH", "")])
    )
    if script is None:
        pytest.skip("the marl-drive console script is not installed (pip install -e . adds it)")
    done = subprocess.run([script, "scenarios"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    _check_listing(done.stdout)


def test_cli_run_and_its_errors(tmp_path):
    out = tmp_path / "run.json"
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "marl_drive.cli",
            "run",
            "merge",
            "--agents",
            "2",
            "--policy",
            "keep_lane",
            "--json",
            str(out),
        ],
        cwd=REPO,
        env=_cli_env(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    assert "ego_0" in done.stdout and "ego_1" in done.stdout
    assert out.is_file()
    bad = subprocess.run(
        [sys.executable, "-m", "marl_drive.cli", "run", "looop"],
        cwd=REPO,
        env=_cli_env(),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert bad.returncode == 2
    assert "unknown scenario" in bad.stderr and "loop" in bad.stderr


# ----------------------------------------------------------------------- observation spaces

SELECTIONS = [
    ("ego",),
    ("neighbors",),
    ("waypoints",),
    ("events",),
    ("signals",),
    ("junction_foes",),
    ("time_left",),
    ("ego", "events"),
    ("waypoints", "neighbors"),
    VECTOR_KINDS,
    "ego",
]


@pytest.mark.parametrize("kinds", SELECTIONS, ids=lambda k: "+".join(k) if not isinstance(k, str) else k)
def test_observation_keys_follow_the_selection(make, kinds):
    want = {kinds} if isinstance(kinds, str) else set(kinds)
    env = make("loop", n_agents=2, observations=kinds, neighbors=3, waypoints=4, junction_foes=2, seed=0)
    shapes = {"ego": (len(EGO_FIELDS),), "events": (len(EVENTS),), "signals": (len(SIGNAL_FIELDS),), "time_left": (1,)}
    nested = {
        "neighbors": {"features": (3, len(NEIGHBOR_FIELDS)), "mask": (3,)},
        "waypoints": {"features": (len(WAYPOINT_LANES), 4, len(WAYPOINT_FIELDS)), "mask": (len(WAYPOINT_LANES), 4)},
        "junction_foes": {"features": (2, len(JUNCTION_FOE_FIELDS)), "mask": (2,)},
    }
    for agent in env.possible_agents:
        space = env.observation_space(agent)
        assert set(space.spaces) == want
        for k in want:
            if k in nested:
                assert {kk: s.shape for kk, s in space[k].spaces.items()} == nested[k]
            else:
                assert space[k].shape == shapes[k]
    episode = run_episode(env, random_policy(0), seed=0, max_steps=30, record=True)
    for obs in [episode.reset_obs] + [t[1] for t in episode.trace]:
        for agent, o in obs.items():
            assert set(o) == want
            assert env.observation_space(agent).contains(o), (agent, o)


@pytest.mark.parametrize("name", BUILTINS)
def test_observations_stay_in_their_space(make, name):
    env = make(name, n_agents=3, seed=1, safety="off", episode_steps=300)
    episode = run_episode(env, random_policy(1), record=True)
    assert len(episode.outcomes) == 3
    for obs in [episode.reset_obs] + [t[1] for t in episode.trace]:
        for agent, o in obs.items():
            assert env.observation_space(agent).contains(o), (name, agent)
            assert np.isfinite(np.concatenate([np.ravel(v) for v in _leaves(o)])).all()
    for _, _, rewards, _, _, _ in episode.trace:
        assert all(np.isfinite(r) and isinstance(r, float) for r in rewards.values())


def _leaves(obs):
    for v in obs.values():
        yield from (_leaves(v) if isinstance(v, dict) else [v])


# --------------------------------------------------------------------- the views agree


def _drive_gym(env, seed, actions):
    """Reset with `seed`, step the actions; (reset observation, [(obs, reward, term, trunc, info)])."""
    first, _ = env.reset(seed=seed)
    trace = []
    for a in actions:
        obs, reward, terminated, truncated, info = env.step(a)
        trace.append((obs, reward, terminated, truncated, info))
        if terminated or truncated:
            break
    return first, trace


@pytest.mark.parametrize("name", BUILTINS)
def test_pettingzoo_and_gymnasium_views_agree(make, name):
    policy = random_policy(7)
    pz = make(name, n_agents=1, seed=3, episode_steps=250)
    episode = run_episode(pz, policy, seed=11, record=True)
    actions = [t[0]["ego_0"] for t in episode.trace]
    gym_env = make.gym(name, seed=3, episode_steps=250)
    first, trace = _drive_gym(gym_env, 11, actions)
    assert_obs_equal(episode.reset_obs["ego_0"], first, "reset")
    assert len(trace) == len(episode.trace) == episode.steps
    for k, ((_, obs, rewards, terms, truncs, infos), (g_obs, g_rew, g_term, g_trunc, g_info)) in enumerate(
        zip(episode.trace, trace, strict=True)
    ):
        assert_obs_equal(obs["ego_0"], g_obs, f"step {k}")
        assert rewards["ego_0"] == g_rew, k
        assert (terms["ego_0"], truncs["ego_0"]) == (g_term, g_trunc), k
        assert infos["ego_0"] == g_info, k


def _copy(tree):
    return {k: _copy(v) if isinstance(v, dict) else np.array(v, copy=True) for k, v in tree.items()}


def _slot(tree, i):
    return {k: _slot(v, i) if isinstance(v, dict) else v[i] for k, v in tree.items()}


@pytest.mark.parametrize("name", ["loop", "merge", "intersection"])
def test_pettingzoo_values_equal_the_core_arrays(make, name):
    env = make(name, n_agents=3, seed=0, episode_steps=200)
    core = env.core
    rng = np.random.default_rng(5)
    # first pass: drive the array core directly
    first = core.reset(5)
    steps = [(None, _copy(first.obs), None)]
    plan = []
    while core.alive.any():
        acts = rng.integers(4, size=core.n)
        step = core.step(acts)
        plan.append(acts)
        steps.append((step, _copy(step.obs), core.ego.progress.copy()))
    # second pass: the same seed and actions through the PettingZoo view
    obs, infos = env.reset(seed=5)
    for i, a in enumerate(env.possible_agents):
        assert_obs_equal(obs[a], _slot(steps[0][1], i), f"reset {a}")
    for k, acts in enumerate(plan):
        live = list(env.agents)
        obs, rewards, terms, truncs, infos = env.step(
            {a: int(acts[i]) for i, a in enumerate(env.possible_agents) if a in live}
        )
        step, arrays, progress = steps[k + 1]
        assert sorted(obs) == sorted(a for i, a in enumerate(env.possible_agents) if step.active[i])
        for i, a in enumerate(env.possible_agents):
            if not step.active[i]:
                continue
            assert_obs_equal(obs[a], _slot(arrays, i), f"step {k} {a}")
            assert rewards[a] == float(step.reward[i])
            assert terms[a] == bool(step.terminated[i]) and truncs[a] == bool(step.truncated[i])
            assert infos[a]["events"] == {e: bool(step.events[i, j]) for j, e in enumerate(EVENTS)}
            assert infos[a]["route_progress"] == float(progress[i])
        assert env.agents == [a for i, a in enumerate(env.possible_agents) if step.alive[i]]
    assert env.agents == []


def test_an_env_pickles_as_a_fresh_env_with_the_same_settings():
    import pickle

    env = marl_drive.make_env("merge", n_agents=2, seed=3, density=5.0)
    try:
        env.reset(seed=3)
        copy = pickle.loads(pickle.dumps(env))
    finally:
        env.close()
    try:
        assert copy.possible_agents == ["ego_0", "ego_1"] and copy.agents == []
        assert copy.core.config.seed == 3
        obs, _ = copy.reset(seed=3)
        assert copy.observation_space("ego_0").contains(obs["ego_0"])
    finally:
        copy.close()

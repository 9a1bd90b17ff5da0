"""Shared fixtures and helpers for the environment tests: real SUMO through libsumo, no mocks.

libsumo holds ONE simulation per process, so every environment a test creates goes through
the `make` fixture: `make(...)` / `make.gym(...)` first close the env they made before (so
two are never open at once) and the fixture closes whatever is still open at teardown. An
autouse check fails any test that leaves a SUMO simulation loaded.

Small road networks for the behaviour tests are built here from plain XML with SUMO's own
netconvert / netgenerate (from the eclipse-sumo wheel), into temporary folders.
"""

from __future__ import annotations

import subprocess
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import gymnasium
import libsumo
import numpy as np
import pytest

import marl_drive
from marl_drive.envs.core import EGO_FIELDS, LANE_ACTIONS, NEIGHBOR_FIELDS, WAYPOINT_FIELDS, WAYPOINT_LANES
from marl_drive.scenarios.cache import sumo_binary

EGO = {name: i for i, name in enumerate(EGO_FIELDS)}  # column of each field in obs["ego"]
NEIGHBOR = {name: i for i, name in enumerate(NEIGHBOR_FIELDS)}
WAYPOINT = {name: i for i, name in enumerate(WAYPOINT_FIELDS)}
WP_LANE = {name: i for i, name in enumerate(WAYPOINT_LANES)}  # left, current, right
KEEP_LANE, SLOW_DOWN, CHANGE_LEFT, CHANGE_RIGHT = (
    LANE_ACTIONS.index(a) for a in ("keep_lane", "slow_down", "change_lane_left", "change_lane_right")
)
BUILTINS = marl_drive.scenarios.names()


sumo_tool = sumo_binary  # path of a SUMO executable (netconvert, netgenerate, ...) from the wheel
BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def benchmark_script(name: str):
    """benchmarks/<name>.py imported as a module (the scripts are not a package)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(name, BENCHMARKS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# ------------------------------------------------------------------------------ fixtures


@pytest.fixture(scope="session", autouse=True)
def marl_drive_cache(tmp_path_factory):
    """Scenario networks and route files go to a temporary cache, not ~/.cache; and
    Stable-Baselines3's logger, which makes a folder per learn() call (in /tmp when
    SB3_LOGDIR is unset), a temporary folder of the session's. No $RAY_ADDRESS: a test's Ray
    is its own instance or a cluster it names, never one of the shell's."""
    with pytest.MonkeyPatch.context() as mp:
        path = tmp_path_factory.mktemp("marl_drive_env_cache")
        mp.setenv("MARL_DRIVE_CACHE", str(path))
        mp.setenv("SB3_LOGDIR", str(tmp_path_factory.mktemp("sb3_logs")))
        mp.delenv("RAY_ADDRESS", raising=False)
        yield path


@pytest.fixture(autouse=True)
def no_simulation_left_open():
    """Every test must close the simulations it starts (one per process)."""
    yield
    if libsumo.simulation.isLoaded():
        libsumo.close()
        pytest.fail("the test left a SUMO simulation open (an env was not closed)")


class EnvMaker:
    """Creates environments one at a time; see the module docstring."""

    def __init__(self):
        self.envs: list = []

    def close_all(self) -> None:
        while self.envs:
            self.envs.pop().close()

    def __call__(self, scenario="loop", **kwargs) -> marl_drive.DrivingParallelEnv:
        """`marl_drive.make_env(scenario, **kwargs)`, after closing the previous env."""
        self.close_all()
        env = marl_drive.make_env(scenario, **kwargs)
        self.envs.append(env)
        return env

    def gym(self, scenario="loop", **kwargs) -> gymnasium.Env:
        """`gymnasium.make("marl_drive/Driving-v0", scenario=..., **kwargs)`, likewise."""
        self.close_all()
        env = gymnasium.make("marl_drive/Driving-v0", scenario=scenario, **kwargs)
        self.envs.append(env)
        return env


@pytest.fixture
def torchrl_env():
    """make(...) builds a TorchRL env, closing the previous one first (one SUMO per process)."""
    made = []

    def make(*args, **kwargs):
        while made:
            made.pop().close()
        env = marl_drive.make_torchrl_env(*args, **kwargs)
        made.append(env)
        return env

    yield make
    while made:
        made.pop().close()


@pytest.fixture
def one_thread():
    """torch on one thread for the test (small networks, steadier timings), restored after."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture
def make():
    maker = EnvMaker()
    yield maker
    maker.close_all()


# ------------------------------------------------------------------------ running episodes


def random_policy(seed: int = 0) -> Callable:
    """A policy drawing uniform lane actions from its own generator."""
    rng = np.random.default_rng(seed)
    return lambda agent, obs, step: int(rng.integers(len(LANE_ACTIONS)))


def observations_in_sumo(env, policy, steps: int):
    """Reset `env` (seed 0) and step it under `policy` (obs dict -> action dict); yields
    (agent, observation) of every ego still in SUMO after each step, while SUMO's state is
    the one observed (so a test can ask libsumo about the same vehicle)."""
    obs, _ = env.reset(seed=0)
    for _ in range(steps):
        in_sumo = set(libsumo.vehicle.getIDList())
        for agent, o in obs.items():
            if agent in in_sumo:  # an ego that arrived this step has its observation from before
                yield agent, o
        obs, *_ = env.step(policy(obs))
        if not env.agents:
            break


def events_of(info: dict) -> set[str]:
    """The names of the events that happened, from one agent's info dict."""
    return {name for name, happened in info["events"].items() if happened}


@dataclass
class Outcome:
    """How one agent's episode ended."""

    step: int  # env steps taken when it ended (1-based)
    terminated: bool
    truncated: bool
    events: set[str]
    reward: float  # reward of the final step
    info: dict


@dataclass
class Episode:
    steps: int
    outcomes: dict[str, Outcome]  # agents that finished, by name
    returns: dict[str, float]
    trace: list = field(default_factory=list)  # (actions, obs, rewards, terms, truncs, infos)
    reset_obs: dict | None = None
    reset_infos: dict | None = None


def run_episode(
    env,
    policy=KEEP_LANE,
    *,
    seed=None,
    max_steps: int | None = None,
    record: bool = False,
    actions_for_done: bool = False,
) -> Episode:
    """Reset `env` (PettingZoo view) and step it until every ego is done or `max_steps`.

    `policy` is an action for everyone, or `policy(agent, obs, step) -> action`. With
    `actions_for_done`, actions are also passed for agents that are already done (they
    must be ignored). Checks the ParallelEnv contract on every step: the returned dicts
    hold exactly the agents that were live, an agent is never both terminated and
    truncated, and it leaves `env.agents` exactly when it is done.
    """
    obs, infos = env.reset(seed=seed)
    assert env.agents == env.possible_agents
    assert set(obs) == set(infos) == set(env.possible_agents)
    episode = Episode(0, {}, {a: 0.0 for a in env.possible_agents}, reset_obs=obs, reset_infos=infos)
    last_obs = dict(obs)
    while env.agents and (max_steps is None or episode.steps < max_steps):
        live = list(env.agents)
        who = env.possible_agents if actions_for_done else live
        actions = {a: policy(a, last_obs.get(a), episode.steps) if callable(policy) else policy for a in who}
        obs, rewards, terms, truncs, infos = env.step(actions)
        episode.steps += 1
        for d in (obs, rewards, terms, truncs, infos):
            assert set(d) == set(live), (sorted(d), live)
        for a in live:
            assert not (terms[a] and truncs[a]), f"{a} terminated and truncated at step {episode.steps}"
            done = terms[a] or truncs[a]
            assert (a in env.agents) == (not done), (a, done, env.agents)
            episode.returns[a] += rewards[a]
            if done:
                episode.outcomes[a] = Outcome(
                    episode.steps, terms[a], truncs[a], events_of(infos[a]), rewards[a], infos[a]
                )
        assert set(env.agents) <= set(live)
        last_obs.update(obs)
        if record:
            episode.trace.append((actions, obs, rewards, terms, truncs, infos))
    return episode


def flat_obs(obs) -> np.ndarray:
    """One agent's (nested dict) observation as one flat float64 vector, keys sorted."""
    if isinstance(obs, dict):
        return np.concatenate([flat_obs(obs[k]) for k in sorted(obs)])
    return np.asarray(obs, dtype=np.float64).ravel()


def assert_obs_equal(a: dict, b: dict, where: str = "") -> None:
    """Two agents' observations have the same keys and exactly the same values."""
    assert isinstance(a, dict) and isinstance(b, dict), where
    assert sorted(a) == sorted(b), where
    for k in a:
        if isinstance(a[k], dict):
            assert_obs_equal(a[k], b[k], f"{where}/{k}")
        else:
            np.testing.assert_array_equal(a[k], b[k], err_msg=f"{where}/{k}")


# ------------------------------------------------------------------------ small road networks

ROAD_LENGTH = 400.0
ROAD_SPEED = 20.0
BLOCKER_POS = 150.0  # where the stopped vehicle stands (front bumper, metres along the road)


def build_straight_road(folder: Path, lanes: int) -> Path:
    """A straight one-edge road `road`, (0, 0) -> (400, 0), with `lanes` lanes, 20 m/s."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "road.nod.xml").write_text(
        f'<nodes><node id="a" x="0" y="0"/><node id="b" x="{ROAD_LENGTH}" y="0"/></nodes>'
    )
    (folder / "road.edg.xml").write_text(
        f'<edges><edge id="road" from="a" to="b" numLanes="{lanes}" speed="{ROAD_SPEED}"/></edges>'
    )
    net = folder / "road.net.xml"
    subprocess.run(
        [sumo_tool("netconvert"), "-n", "road.nod.xml", "-e", "road.edg.xml", "-o", net.name],
        cwd=folder,
        check=True,
        capture_output=True,
    )
    return net


def write_sumocfg(folder: Path, name: str, net: Path, routes: str) -> Path:
    """A .sumocfg naming `net` and a route file holding `routes` (XML text)."""
    (folder / f"{name}.rou.xml").write_text(routes)
    cfg = folder / f"{name}.sumocfg"
    cfg.write_text(
        f'<configuration><input><net-file value="{net.name}"/>'
        f'<route-files value="{name}.rou.xml"/></input></configuration>'
    )
    return cfg


BLOCKER_ROUTES = f"""<routes>
  <vehicle id="blocker" depart="0" departLane="0" departPos="{BLOCKER_POS}" departSpeed="0">
    <route edges="road"/>
    <stop lane="road_0" endPos="{BLOCKER_POS}" duration="100000"/>
  </vehicle>
</routes>"""


@dataclass
class StraightRoad:
    net: Path  # no traffic of its own (a .net.xml alone gets generated traffic)
    empty: Path  # .sumocfg: the road and no other vehicles
    blocked: Path  # .sumocfg: a vehicle stopped on lane 0 at BLOCKER_POS


@pytest.fixture(scope="session")
def straight_road(tmp_path_factory) -> Callable[[int], StraightRoad]:
    """straight_road(lanes) -> the road's files (built once per lane count)."""
    built: dict[int, StraightRoad] = {}

    def get(lanes: int) -> StraightRoad:
        if lanes not in built:
            folder = tmp_path_factory.mktemp(f"road_{lanes}_lanes")
            net = build_straight_road(folder, lanes)
            built[lanes] = StraightRoad(
                net,
                write_sumocfg(folder, "empty", net, "<routes/>"),
                write_sumocfg(folder, "blocked", net, BLOCKER_ROUTES),
            )
        return built[lanes]

    return get


def road_mission(
    lane: int = 0, pos: float = 20.0, speed: float = 15.0, goal: float | None = ROAD_LENGTH - 10.0
) -> marl_drive.scenarios.Mission:
    return marl_drive.scenarios.Mission(
        route=("road",), start_lane=lane, start_pos=pos, goal_pos=goal, start_speed=speed
    )


@pytest.fixture(scope="session")
def grid_net(tmp_path_factory) -> Path:
    """A 3x3 two-lane grid (100 m blocks) made by netgenerate."""
    path = tmp_path_factory.mktemp("grid") / "grid.net.xml"
    subprocess.run(
        [
            sumo_tool("netgenerate"),
            "--grid",
            "--grid.number",
            "3",
            "--grid.length",
            "100",
            "--default.lanenumber",
            "2",
            "--no-turnarounds",
            "true",
            "-o",
            str(path),
        ],
        check=True,
        capture_output=True,
    )
    return path

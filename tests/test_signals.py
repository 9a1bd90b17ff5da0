"""The `signals` observation: the next traffic light on each ego's route, read from SUMO.
Real SUMO through libsumo; the reference is libsumo's own getNextTLS for the same vehicle."""

from __future__ import annotations

import os

import libsumo
import numpy as np
import pytest
import sumo
import torch

import marl_drive
from conftest import observations_in_sumo
from marl_drive.constants import SIGNAL_COLOURS, SIGNAL_FIELDS
from marl_drive.envs import make_torchrl_env
from marl_drive.policies import make_policy

RANGE = 60.0
RILSA = os.path.join(
    sumo.SUMO_HOME, "tools", "sumolib", "scenario", "scenarios", "RealWorld", "RiLSA_example1", "rilsa1.net.xml"
)


def _expected(vid: str, signal_range: float) -> np.ndarray:
    want = np.zeros(len(SIGNAL_FIELDS), np.float32)
    upcoming = libsumo.vehicle.getNextTLS(vid)
    if upcoming and upcoming[0][2] <= signal_range:
        _tls, _link, distance, state = upcoming[0]
        want[0], want[1] = 1.0, distance
        if state in SIGNAL_COLOURS:
            want[SIGNAL_COLOURS[state]] = 1.0
    return want


def _drive_and_compare(env, policy, steps: int) -> dict[str, int]:
    """Step `env` under `policy`; after every step each live ego's `signals` must equal what
    libsumo reports for it. Returns how often each colour was seen."""
    seen = {"red": 0, "yellow": 0, "green": 0, "present": 0}
    for agent, o in observations_in_sumo(env, policy, steps):
        np.testing.assert_allclose(o["signals"], _expected(agent, RANGE), atol=1e-4, err_msg=agent)
        assert env.observation_space(agent)["signals"].contains(o["signals"])
        for k, name in enumerate(SIGNAL_FIELDS):
            if name in seen:
                seen[name] += int(o["signals"][k] > 0)
    return seen


def test_signals_follow_the_lights_on_the_intersection(make):
    env = make("intersection", n_agents=4, seed=0, observations=("ego", "signals"), signal_range=RANGE)
    seen = _drive_and_compare(env, make_policy("sumo", env), steps=250)
    # the egos approach a signalised junction: every one sees it, red and green both occur
    assert seen["present"] > 100 and seen["red"] > 0 and seen["green"] > 0, seen
    red, green = SIGNAL_FIELDS.index("red"), SIGNAL_FIELDS.index("green")
    obs, _ = env.reset(seed=0)
    one_colour = [o["signals"][red : green + 1].sum() for o in obs.values() if o["signals"][0]]
    assert one_colour and all(s == 1.0 for s in one_colour)  # one-hot: a light is one colour at a time


def test_no_lights_no_signal(make):
    env = make("loop", n_agents=2, seed=0, observations=("signals",))
    obs, _ = env.reset(seed=0)
    for _ in range(30):
        assert all(not o["signals"].any() for o in obs.values())
        obs, *_ = env.step({a: 0 for a in env.agents})


def test_signals_on_a_real_signalised_network(make):
    """RiLSA example 1: a real signalised junction layout shipped with SUMO."""
    env = make(RILSA, n_agents=4, seed=3, observations=("ego", "signals"), signal_range=RANGE)
    seen = _drive_and_compare(env, make_policy("sumo", env), steps=200)
    assert seen["present"] > 0, seen


def test_signal_range_is_validated():
    with pytest.raises(ValueError, match="signal_range"):
        marl_drive.make_env("intersection", n_agents=1, observations=("signals",), signal_range=0)


def test_signals_in_every_scene_of_a_batched_env():
    """Two scenes in one simulation: each scene's egos see their own scene's light."""
    env = make_torchrl_env("intersection", n_agents=2, num_envs=2, seed=0, observations=("ego", "signals"))
    try:
        td = env.reset()
        assert td["agents", "observation", "signals"].shape == (2, 2, len(SIGNAL_FIELDS))
        present = torch.zeros(2, 2)
        for _ in range(40):
            td["agents", "action"] = torch.zeros(2, 2, dtype=torch.int64)
            td = env.step(td)["next"]
            sig = td["agents", "observation", "signals"]
            present += sig[..., 0]
            assert ((sig[..., 1] >= 0) & (sig[..., 1] <= 100.0)).all()
        assert (present > 0).all()  # every ego of both scenes approaches the junction
    finally:
        env.close()

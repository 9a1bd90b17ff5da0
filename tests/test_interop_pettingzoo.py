"""Any PettingZoo ParallelEnv in marl_drive's trainers (`marl_drive.envs.from_pettingzoo`,
`marl-drive train env.factory=pkg.mod:make_env`): MPE2's simple_spread (discrete and
continuous), and marl_drive's own env behind a PettingZoo wrapper (agents that leave one by
one) on the generic path, checked against the array fast path."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from pettingzoo.utils import BaseParallelWrapper
from torchrl.envs.utils import check_env_specs

import marl_drive
from marl_drive.envs import DrivingTorchEnv, from_pettingzoo
from marl_drive.envs.pettingzoo_env import PettingZooTorchEnv
from marl_drive.train import compose, train_from_config
from marl_drive.train.config import ConfigError

mpe2 = pytest.importorskip("mpe2")
from mpe2 import simple_spread_v4  # noqa: E402

HERE = Path(__file__).resolve().parent
SPREAD = ["env.factory=mpe2.simple_spread_v4:parallel_env", "env.factory_kwargs.max_cycles=25", "env.n_agents=3"]
# egos stop (slow_down) and are done after 3 s not moving: agents leave at chosen times
STAGGERED = dict(
    scenario="loop", n_agents=3, seed=0, episode_steps=40, done_on={"not_moving": True}, not_moving_seconds=3.0
)


def returns(run_dir: Path) -> list[float]:
    return [float(r[1]) for r in csv.reader(open(run_dir / "csv" / "scalars" / "episode_return.csv"))]


def test_mpe2_env_passes_torchrl_checks_in_the_agents_layout():
    env = from_pettingzoo(simple_spread_v4.parallel_env(max_cycles=25), seed=0)
    try:
        assert isinstance(env, PettingZooTorchEnv) and env.n_agents == 3
        check_env_specs(env)
        td = env.rollout(30, break_when_any_done=False)
        done = td["next", "done"].squeeze(-1)
        assert done.nonzero().flatten().tolist() == [24]  # max_cycles: every agent leaves at once
        assert td["next", "agents", "mask"][:24].all() and not td["next", "agents", "mask"][24].any()
        ret = td["next", "agents", "info", "episode_return"][24]
        torch.testing.assert_close(ret, td["next", "agents", "reward"][:25].sum(0).squeeze(-1))
    finally:
        env.close()


def test_agents_with_different_spaces_are_a_clear_error():
    sys.path.insert(0, str(HERE))
    try:
        from pettingzoo_factories import two_kinds_of_agents

        with pytest.raises(ValueError, match=r"agent 'agent_0' has observation_space Box.*pad_observations_v0"):
            from_pettingzoo(two_kinds_of_agents)
    finally:
        sys.path.remove(str(HERE))
    from marl_drive.train import common

    with pytest.raises(ConfigError, match="bad environment settings: .*observation_space"):
        common.spec_env(compose(["algo=ppo", "env.factory=mpe2.simple_adversary_v3:parallel_env", "env.n_agents=3"]))
    with pytest.raises(ConfigError, match="env.n_agents=1, but env.factory=.* makes an env of 3 agents"):
        common.spec_env(compose(["algo=ppo", *SPREAD[:2]]))
    with pytest.raises(ConfigError, match="DQN needs discrete actions, but the env's actions are Bounded"):
        train_from_config(compose(["algo=dqn", *SPREAD, "env.factory_kwargs.continuous_actions=true"]))
    with pytest.raises(ConfigError, match="env.num_envs=2 with env.factory"):
        compose(["algo=ppo", *SPREAD, "env.num_envs=2"])
    with pytest.raises(TypeError, match="not a pettingzoo.ParallelEnv"):
        from_pettingzoo(lambda: object())


def test_generic_path_matches_the_fast_path_when_agents_leave_one_by_one():
    actions = torch.zeros(45, 3, dtype=torch.int64)
    actions[:, 0] = 1  # slow_down: ego 0 stops and leaves first

    def rollout(env):
        out, td = [], env.reset()
        try:
            for t in range(45):
                td["agents", "action"] = actions[t]
                nxt = env.step(td)["next"]
                out.append(nxt.clone())
                if nxt["done"].all():
                    break
                td = nxt
        finally:
            env.close()
        return torch.stack(out)

    generic_env = from_pettingzoo(BaseParallelWrapper(marl_drive.make_env(**STAGGERED)))
    assert isinstance(generic_env, PettingZooTorchEnv)
    generic = rollout(generic_env)
    fast_env = from_pettingzoo(marl_drive.make_env(**STAGGERED))
    assert isinstance(fast_env, DrivingTorchEnv)  # marl_drive's own env: the array fast path
    fast = rollout(fast_env)
    left = generic["agents", "done"].squeeze(-1).float().argmax(0).tolist()
    assert left[0] < left[1] == left[2] == len(generic) - 1  # ego 0 left first, the others at the time limit
    for key in [
        ("agents", "reward"),
        ("agents", "terminated"),
        ("agents", "truncated"),
        ("agents", "mask"),
        ("agents", "observed"),  # what a centralised critic reads: the same on both paths
        ("agents", "info", "episode_return"),
        "done",
        ("agents", "observation", "ego"),
        ("agents", "observation", "neighbors", "features"),
    ]:
        torch.testing.assert_close(generic[key], fast[key], msg=str(key))


@pytest.mark.slow
def test_ppo_learns_on_mpe2_simple_spread(tmp_path):
    cfg = compose(
        [
            "algo=ppo",
            *SPREAD,
            "collector.total_frames=6000",
            "collector.frames_per_batch=500",
            "algo.minibatch_size=100",
            "algo.epochs=4",
            "algo.lr=1e-3",
            "model=small",
            "logger=csv",
            f"run_dir={tmp_path / 'run'}",
            "seed=0",
            "collector.isolate=false",
        ]
    )
    train_from_config(cfg)
    curve = returns(tmp_path / "run")  # mean episode return per iteration (20 episodes each)
    first, last = np.mean(curve[:3]), np.mean(curve[-3:])
    print(f"PPO on simple_spread_v4: episode return {first:.1f} (first 3 iterations) -> {last:.1f} (last 3)")
    assert len(curve) == 12 and last > first + 2.0, curve


def test_ppo_trains_on_continuous_mpe2_actions_within_their_box(tmp_path):
    cfg = compose(
        [
            "algo=ppo",
            *SPREAD,
            "env.factory_kwargs.continuous_actions=true",
            "collector.total_frames=500",
            "collector.frames_per_batch=250",
            "algo.minibatch_size=125",
            "algo.epochs=1",
            "model=small",
            "logger=csv",
            f"run_dir={tmp_path / 'run'}",
            "seed=0",
            "collector.isolate=false",
        ]
    )
    env = from_pettingzoo(simple_spread_v4.parallel_env(max_cycles=25, continuous_actions=True))
    spec = env.action_spec["agents", "action"]
    env.close()
    assert tuple(spec.shape) == (3, 5) and float(spec.space.low.min()) == 0.0 and float(spec.space.high.max()) == 1.0
    out = train_from_config(cfg)
    assert out["counters"].frames == 500 and len(returns(tmp_path / "run")) == 2
    assert np.isfinite(out["loss_objective"]) and np.isfinite(out["loss_critic"])


@pytest.mark.slow
def test_cli_trains_ppo_on_a_factory_env_whose_agents_leave_one_by_one(tmp_path):
    """`marl-drive train env.factory=...` in a collection worker process (the factory is
    imported there), on marl_drive's env through the generic path: the training return rises
    over the run."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(HERE), str(HERE.parent), os.environ.get("PYTHONPATH", "")])}
    run = tmp_path / "run"
    cmd = [
        sys.executable,
        "-m",
        "marl_drive.cli",
        "train",
        "algo=ppo",
        "env.factory=pettingzoo_factories:wrapped_driving_env",
        "env.factory_kwargs.scenario=loop",
        "env.factory_kwargs.n_agents=2",
        "env.factory_kwargs.seed=0",
        "env.factory_kwargs.episode_steps=200",
        "env.n_agents=2",
        "model=small",
        "collector.total_frames=8000",
        "collector.frames_per_batch=1000",
        "algo.minibatch_size=250",
        "algo.epochs=4",
        "algo.lr=1e-3",
        "logger=csv",
        f"run_dir={run}",
        "seed=0",
        "logger.progress_bar=false",
    ]
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "factory: pettingzoo_factories:wrapped_driving_env" in (run / "config.yaml").read_text()
    curve = returns(run)
    print(f"PPO through env.factory on the wrapped driving env: episode return per iteration {curve}")
    assert len(curve) == 8 and np.mean(curve[-2:]) > np.mean(curve[:2]) + max(30.0, 0.2 * abs(np.mean(curve[:2]))), (
        curve
    )

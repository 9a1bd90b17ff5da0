"""Scenes in the core and the batched TorchRL view: K copies of a scenario in one SUMO
simulation, each with its own traffic, egos and episode; scenes that reset alone; egos that
respawn. Real SUMO through libsumo."""

from __future__ import annotations

import glob
import os

import libsumo
import numpy as np
import pytest
import sumo
import torch
from torchrl.collectors import Collector
from torchrl.envs.utils import check_env_specs, step_mdp

import marl_drive
from marl_drive.envs import ACTION_TYPES, OBSERVATION_KINDS
from marl_drive.envs.core.events import COLLISION, EVENTS
from marl_drive.envs.torchrl_env import GROUP

GAME = os.path.join(sumo.SUMO_HOME, "tools", "game")
CROSS = glob.glob(os.path.join(GAME, "cross", "*.net.xml"))[0]  # a real signalised crossing


def scene_positions(prefix: str) -> dict:
    return {v: libsumo.vehicle.getPosition(v) for v in libsumo.vehicle.getIDList() if v.startswith(prefix)}


def rollout(env, steps: int, seed: int = 0, actions=None):
    """Step with seeded random actions through step_and_maybe_reset (as collectors do);
    returns the list of per-step tensordicts (each with "next")."""
    gen = torch.Generator().manual_seed(seed)
    spec = env.full_action_spec[GROUP, "action"]
    td = env.reset()
    out = []
    for t in range(steps):
        if actions is None:
            if spec.dtype == torch.int64:
                a = torch.randint(0, 4, spec.shape, generator=gen)
            else:
                low, high = spec.space.low, spec.space.high
                a = low + (high - low) * torch.rand(spec.shape, generator=gen)
        else:
            a = actions(t)
        td.set((GROUP, "action"), a)
        td, nxt = env.step_and_maybe_reset(td)
        out.append(td.clone())
        td = nxt
    return out


# -- specs ------------------------------------------------------------------------------------
@pytest.mark.parametrize("num_envs", [1, 3])
@pytest.mark.parametrize("action", ACTION_TYPES)
def test_batched_specs_pass_check_env_specs(torchrl_env, action, num_envs):
    env = torchrl_env("loop", n_agents=2, action=action, num_envs=num_envs, seed=0)
    check_env_specs(env, seed=0)
    assert env.batch_size == (num_envs,)
    assert env.full_observation_spec[GROUP].shape == (num_envs, 2)
    assert env.full_action_spec[GROUP, "action"].shape[:2] == (num_envs, 2)
    assert env.full_done_spec["done"].shape == (num_envs, 1)
    assert env.full_reward_spec[GROUP, "reward"].shape == (num_envs, 2, 1)


def test_batched_specs_with_every_observation_kind(torchrl_env):
    env = torchrl_env(
        "intersection", n_agents=2, num_envs=2, seed=0, observations=OBSERVATION_KINDS, occupancy_size=16, rgb_size=16
    )
    check_env_specs(env, seed=0)


def test_dict_views_refuse_scenes_and_respawn_naming_the_torchrl_view():
    with pytest.raises(ValueError, match="make_torchrl_env"):
        marl_drive.make_env("loop", num_envs=2)
    with pytest.raises(ValueError, match="make_torchrl_env"):
        marl_drive.make_env("loop", respawn=True)
    import gymnasium as gym

    with pytest.raises(ValueError, match="make_torchrl_env"):
        gym.make("marl_drive/Driving-v0", scenario="loop", num_envs=2)


def test_bad_num_envs_is_a_clear_error():
    with pytest.raises(ValueError, match="num_envs"):
        marl_drive.make_torchrl_env("loop", num_envs=0)
    with pytest.raises(ValueError, match="bubbles or social agents"):
        marl_drive.make_torchrl_env("loop", num_envs=2, bubbles=[{"zone": {"circle": [0, 0, 30]}}])


# -- isolation ---------------------------------------------------------------------------------
def _world_neighbours(core, obs):
    """World x of every observed neighbour, with the scene of the ego that observed it."""
    feats, mask = obs["neighbors"]["features"], obs["neighbors"]["mask"].astype(bool)
    z = core.ego.z[:, None] + (feats[..., 0] + 1j * feats[..., 1]) * core.ego.u[:, None]
    scene = np.broadcast_to(core.scene[:, None], mask.shape)
    return z[mask].real, scene[mask]


@pytest.mark.parametrize("scenario", ["loop", CROSS])
def test_scenes_never_see_each_other(torchrl_env, scenario):
    env = torchrl_env(scenario, n_agents=3, num_envs=3, seed=1, density=40.0, neighbor_radius=400.0)
    core = env.core
    seen = 0
    step = core.reset(seed=1)
    for _ in range(60):
        x, scene = _world_neighbours(core, step.obs)
        for k in range(core.num_envs):  # every neighbour lies in the observer's own scene
            lo, hi = core.scenes.x_range(k)
            assert ((x[scene == k] >= lo - 1) & (x[scene == k] <= hi + 1)).all()
        seen += x.size
        if not core.alive.any():
            break
        step = core.step(np.zeros(core.n, np.int64))
    assert seen > 0  # neighbours were observed at all


def test_scene_rasters_show_only_their_own_scene(torchrl_env):
    """At the start every scene's ego i stands on the same spot of its own copy of the map,
    and the vehicles around it are its own scene's: the drivable area is the same image in
    every scene and equal to the one-scene env's."""
    kinds = ("ego", "drivable_area", "occupancy_grid")
    env = torchrl_env("merge", n_agents=2, num_envs=3, seed=0, observations=kinds, occupancy_size=32)
    td = env.reset()
    area = td[GROUP, "observation", "drivable_area"]
    assert area.sum() > 0
    for k in range(1, 3):
        assert torch.equal(area[k], area[0])
    ego = td[GROUP, "observation", "ego"]
    assert torch.allclose(ego[1, :, :3], ego[0, :, :3], atol=1e-3)  # scene-local x, y, heading
    env = torchrl_env("merge", n_agents=2, seed=0, observations=kinds, occupancy_size=32)
    one = env.reset()
    assert torch.equal(one[GROUP, "observation", "drivable_area"], area[0])


# -- resets ----------------------------------------------------------------------------------
def test_a_scene_resets_alone_and_the_others_go_on(torchrl_env):
    env = torchrl_env("loop", n_agents=2, num_envs=3, seed=0)
    core = env.core
    td = env.reset()
    for _ in range(30):
        td.set((GROUP, "action"), torch.zeros(3, 2, dtype=torch.int64))
        td = step_mdp(env.step(td))
    before = {k: scene_positions(core.scenes.prefixes[k]) for k in range(3)}
    egos_before = core.ego.z.copy()
    reset = td.clone()
    reset.set("_reset", torch.tensor([[False], [True], [False]]))
    out = env.reset(reset)
    # scenes 0 and 2: nothing moved, nothing removed; scene 1: its vehicles removed and re-added
    assert scene_positions(core.scenes.prefixes[0]) == before[0]
    assert scene_positions(core.scenes.prefixes[2]) == before[2]
    assert scene_positions(core.scenes.prefixes[1]) == {}  # the re-added ones enter at the next step
    assert out[GROUP, "mask"].tolist() == [[True, True], [False, False], [True, True]]
    assert not out["done"].any()
    td = out
    td.set((GROUP, "action"), torch.zeros(3, 2, dtype=torch.int64))
    nxt = env.step(td)["next"]
    assert nxt[GROUP, "mask"].all()  # scene 1's egos are in
    assert nxt[GROUP, "reward"][1].abs().sum() == 0  # their first step carries no transition
    after = scene_positions(core.scenes.prefixes[1])
    assert set(core.agent_ids[2:4]) <= set(after)
    assert len(after) >= len(before[1]) - 2  # its initial traffic is back (flows aside)
    # the other scenes continued from where they were: each vehicle moved at most one step
    moved = np.abs(core.ego.z - egos_before)[[0, 1, 4, 5]]
    assert (moved < 40.0 * core.dt + 1e-6).all()
    start = core.ego.progress[2:4]
    assert (start < core.ego.progress[[0, 1]]).all()  # scene 1 starts its episode again
    assert core.scene_steps.tolist() == [31, 0, 31]


def test_scene_clocks_end_each_scene_at_its_own_time_limit(torchrl_env):
    env = torchrl_env("loop", n_agents=1, num_envs=2, seed=0, episode_steps=12, observations=("ego", "time_left"))
    core = env.core
    env.reset()
    core.step(np.zeros(2, np.int64))
    core.reset_scenes([1])  # scene 1 now runs 2 steps behind scene 0 (one to insert it)
    ends = {0: [], 1: []}
    for t in range(30):
        if core.scene_over.any():
            core.reset_scenes(core.scene_over)
        step = core.step(np.zeros(2, np.int64))
        # each ego observes its own scene's clock, 0 on the step of the limit
        assert step.obs["time_left"][:, 0] == pytest.approx(1 - core.scene_steps / 12)
        for k in range(2):
            if step.truncated[k]:
                ends[k].append(t)
                assert step.events[k, EVENTS.index("reached_max_steps")]
                assert step.obs["time_left"][k, 0] == 0
    assert ends[0][:2] == [10, 23] and ends[1][:2] == [12, 25]


def test_same_seed_same_actions_same_batch_of_episodes(torchrl_env):
    def run():
        env = torchrl_env("loop", n_agents=2, num_envs=3, seed=7, episode_steps=40, safety="off")
        steps = rollout(env, 130, seed=3)
        return torch.stack(steps)

    a, b = run(), run()
    assert a["next", "done"].sum() > 0  # scenes ended and were reset alone
    for key in [
        (GROUP, "observation", "ego"),
        (GROUP, "observation", "neighbors", "features"),
        ("next", GROUP, "reward"),
        ("next", GROUP, "mask"),
        ("next", "done"),
    ]:
        assert torch.equal(a[key], b[key]), key


def test_the_collector_resets_finished_scenes_and_never_steps_stale_state(torchrl_env):
    def make():
        return marl_drive.make_torchrl_env("loop", n_agents=2, num_envs=3, seed=0, episode_steps=25, safety="off")

    collector = Collector(make, policy=None, frames_per_batch=3 * 90, total_frames=3 * 90)
    try:
        batch = next(iter(collector))
    finally:
        collector.shutdown()
    assert batch.batch_size == (3, 90)
    done = batch["next", "done"].squeeze(-1)  # (3, T)
    assert done.sum() >= 6  # every scene ended at least twice (time limit 25)
    mask, nmask = batch[GROUP, "mask"], batch["next", GROUP, "mask"]
    reward = batch["next", GROUP, "reward"].squeeze(-1)
    for k in range(3):
        for t in torch.nonzero(done[k]).flatten().tolist():
            if t + 1 < done.shape[1]:
                assert not mask[k, t + 1].any()  # the restarted scene: nobody acts on stale state
                assert reward[k, t + 1].abs().sum() == 0
                assert nmask[k, t + 1].all()  # and the next step brings its new egos
                progress = batch["next", GROUP, "info", "route_progress"][k, t + 1]
                start = batch[GROUP, "info", "route_progress"][k, 0]  # after the first reset
                assert torch.allclose(progress, start, atol=0.5)  # they start at their missions' start again
    assert (reward[~mask] == 0).all()  # slots that were not live earn nothing


def test_scene_statistics_match_one_scene_episodes(torchrl_env):
    """The same scenario and policy give the same kind of episodes in a scene of a K=4 env
    as in a one-scene env: mean speed, mean reward per step and outcome rates."""

    def stats(env, episodes_per_env: int):
        core = env.core
        speeds, rewards, goals = [], [], []
        for ep in range(episodes_per_env):
            step = core.reset(seed=ep)
            while core.alive.any():
                step = core.step(np.zeros(core.n, np.int64))
                speeds.append(core.ego.speed[step.active])
                rewards.append(step.reward[step.active])
                goals.append(step.events[step.terminated | step.truncated][:, EVENTS.index("reached_goal")])
        return np.concatenate(speeds).mean(), np.concatenate(rewards).mean(), np.concatenate(goals).mean()

    one = stats(torchrl_env("merge", n_agents=3, seed=0, episode_steps=300), 4)
    four = stats(torchrl_env("merge", n_agents=3, num_envs=4, seed=0, episode_steps=300), 1)
    assert four[0] == pytest.approx(one[0], rel=0.1)
    assert four[1] == pytest.approx(one[1], rel=0.1)
    assert four[2] == pytest.approx(one[2], abs=0.15)


# -- respawn -----------------------------------------------------------------------------------
def test_respawned_egos_refill_their_slots_safely(torchrl_env):
    env = torchrl_env(
        "loop", n_agents=4, num_envs=2, seed=0, respawn=True, safety="off", episode_steps=250, density=10.0
    )
    steps = torch.stack(rollout(env, 260, seed=1))
    nxt = steps["next"]
    done = nxt[GROUP, "done"].squeeze(-1)  # (T, K, N)
    term = nxt[GROUP, "terminated"].squeeze(-1)
    collided = nxt[GROUP, "info", "events"][..., COLLISION]
    assert term.sum() >= 4  # random lane changes with safety off crash egos
    mask, nmask = steps[GROUP, "mask"], nxt[GROUP, "mask"]
    live = mask.float().mean()
    assert live > 0.9  # slots are live nearly all the time
    T = done.shape[0]
    for t, k, i in torch.nonzero(term).tolist():
        if t + 2 < T and not nxt["done"][t, k]:
            assert not mask[t + 1, k, i]  # the step after: SUMO inserts the new ego
            assert not done[t + 1, k, i]
            if nmask[t + 1, k, i]:  # inserted: a new trajectory in the same slot, clear of others
                first = nxt[GROUP, "observation", "neighbors"][t + 1, k, i]
                f = first["features"][first["mask"].bool()]  # rel x, rel y, heading, speed, length, width
                apart = (f[:, 0].abs() > (5.0 + f[:, 4]) / 2) | (f[:, 1].abs() > (1.8 + f[:, 5]) / 2)
                assert apart.all()  # no vehicle overlaps the new ego's box
                assert not collided[t + 1, k, i]
                assert nxt[GROUP, "info", "episode_return"][t + 1, k, i] == 0
    # a respawn scene ends at its time limit, every slot truncated
    ends = torch.nonzero(nxt["done"].squeeze(-1)).tolist()
    assert [t for t, _ in ends][:2] == [249, 249]
    t = ends[0][0]
    assert done[t].all() and not nxt["terminated"][t].any()


def test_respawn_keeps_the_pettingzoo_rule_out_of_the_core_and_counts_live_egos():
    core = marl_drive.make_core("loop", n_agents=3, seed=0, respawn=True, safety="off", episode_steps=200)
    try:
        core.reset()
        rng = np.random.default_rng(0)
        finished = 0
        for _ in range(199):
            step = core.step(rng.integers(0, 4, core.n))
            finished += int((step.terminated | step.truncated).sum())
            assert (core.alive | core.pending | core.waiting).all()  # every slot holds or awaits an ego
        assert finished >= 1
    finally:
        core.close()


def test_a_custom_sumocfg_runs_as_scenes_and_a_scene_reset_brings_its_stops_back(torchrl_env, straight_road):
    """A user's .sumocfg with its own vehicle (stopped on lane 0 by a <stop>): every scene
    has it, and a scene restarted alone gets it back, still stopped, so the scene's keep_lane
    ego halts behind it as the other scene's does."""
    from conftest import BLOCKER_POS, road_mission

    env = torchrl_env(
        straight_road(1).blocked,
        n_agents=1,
        num_envs=2,
        missions=[road_mission(lane=0)],
        safety="on",
        seed=0,
        episode_steps=400,
    )
    core = env.core
    core.reset()
    for _ in range(5):
        core.step(np.zeros(2, np.int64))
    core.reset_scenes([1])
    for _ in range(150):
        core.step(np.zeros(2, np.int64))
    stopped = {v: libsumo.vehicle.getLanePosition(v) for v in libsumo.vehicle.getIDList() if "blocker" in v}
    assert sorted(stopped) == ["s0_blocker", "s1_blocker"]
    assert all(abs(p - BLOCKER_POS) < 1.0 for p in stopped.values())
    front = core.ego.progress + 0.5 * 5.0
    assert (front < BLOCKER_POS).all() and (core.ego.speed < 0.5).all()  # both egos wait behind it


def test_unbatched_respawn_ends_the_episode_only_at_its_time_limit(torchrl_env):
    env = torchrl_env("loop", n_agents=1, respawn=True, safety="off", seed=0, episode_steps=60)
    steps = torch.stack(rollout(env, 60, seed=2))
    term = steps["next", GROUP, "terminated"].squeeze(-1)
    assert term.sum() >= 1  # the ego crashed at least once and was replaced
    root = steps["next", "done"].squeeze(-1)
    assert root.nonzero().flatten().tolist() == [59]


def test_a_batched_single_scene_with_bubbles_restarts_whole(torchrl_env):
    from test_bubbles import BUBBLE

    env = torchrl_env("loop", n_agents=1, num_envs=1, seed=0, episode_steps=5, bubbles=[BUBBLE])
    steps = rollout(env, 12, seed=0)
    assert sum(int(s["next", "done"].sum()) for s in steps) == 2


def test_background_sizes_are_read_afresh_after_a_scene_reset(torchrl_env):
    """A vehicle re-added by a scene reset draws its vType again: its size is read again."""
    env = torchrl_env("merge", n_agents=2, num_envs=2, seed=0, episode_steps=60)
    core = env.core
    core.reset()
    for t in range(300):
        if core.scene_over.any():
            core.reset_scenes(core.scene_over)
        core.step(np.zeros(core.n, np.int64))
        if t % 20 == 0:
            table = core.sim.read_table()
            sumo_lengths = np.array([libsumo.vehicle.getLength(v) for v in table.ids])
            assert np.allclose(table.length, sumo_lengths)


def test_a_restarted_scene_starts_with_straight_wheels(torchrl_env):
    env = torchrl_env("loop", n_agents=1, num_envs=2, action="continuous", seed=0)
    core = env.core
    core.reset()
    for _ in range(3):
        core.step(np.tile([0.5, 0.0, 0.8], (2, 1)))
    core.reset_scenes([1])
    step = core.step(np.tile([0.5, 0.0, 0.8], (2, 1)))
    assert step.alive[1] and step.obs["ego"][1, 11] == 0.0  # the steering field
    assert step.obs["ego"][0, 11] != 0.0


def test_one_scene_runs_route_files_that_cannot_be_copied_into_scenes(tmp_path):
    """A .sumocfg whose routes hold a walking person: fine for one scene, as before scenes
    existed; several scenes of it are refused with a message that says so."""
    built = marl_drive.scenarios.build("loop", 1)
    (tmp_path / "r.rou.xml").write_text(
        '<routes><vType id="car"/><route id="r" edges="ring_0 ring_1"/>'
        '<vehicle id="v" type="car" route="r" depart="1"/>'
        '<person id="p" depart="0"><walk edges="ring_0 ring_1"/></person></routes>'
    )
    cfg = tmp_path / "c.sumocfg"
    cfg.write_text(
        f'<configuration><input><net-file value="{built.net_file}"/>'
        '<route-files value="r.rou.xml"/></input></configuration>'
    )
    env = marl_drive.make_env(str(cfg), n_agents=1, seed=0)
    try:
        env.reset(seed=0)
        for _ in range(5):
            env.step({a: 0 for a in env.agents})
    finally:
        env.close()
    with pytest.raises(marl_drive.scenarios.ScenarioError, match="num_envs=1"):
        marl_drive.make_torchrl_env(str(cfg), n_agents=1, num_envs=2)

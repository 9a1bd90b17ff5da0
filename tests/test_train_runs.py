"""Runs around the algorithms: run folder contents (config, provenance, wandb offline, CSV),
checkpoints and resume, evaluation of a checkpoint, two collector workers, and bad input
rejected before any simulation starts."""

from __future__ import annotations

import json
import os
from pathlib import Path

import libsumo
import pytest
import torch
from omegaconf import OmegaConf

import marl_drive
from marl_drive.cli import main as cli_main
from marl_drive.train import ConfigError, compose, evaluate, train_from_config
from marl_drive.train.common import find_checkpoint
from test_train_algorithms import fast_config, network_params


def test_run_folder_has_config_provenance_wandb_offline_and_csv(tmp_path, capsys):
    cfg = fast_config(tmp_path, "ppo", "logger=default", "env.n_agents=2")
    run = Path(train_from_config(cfg)["run_dir"])
    assert (run / "config.yaml").read_text().count("n_agents: 2") == 1
    provenance = json.loads((run / "provenance.json").read_text())
    assert provenance["git"]["revision"] and provenance["packages"]["torchrl"].startswith("0.15")
    assert provenance["marl_drive"]["version"] == marl_drive.__version__
    assert list((run / "wandb").glob("offline-run-*")), "wandb should write an offline run under run_dir"
    assert (run / "csv" / "scalars" / "loss_objective.csv").is_file()
    assert "frames" in capsys.readouterr().err  # the progress bar


def test_resume_continues_from_the_checkpoint(tmp_path):
    first = train_from_config(fast_config(tmp_path, "dqn", "env.n_agents=2"))
    run = Path(first["run_dir"])
    saved = network_params(run / "checkpoints" / "iter_000002.pt")
    # a checkpoint saved before a model key existed (here model.init_action) still resumes
    old = torch.load(run / "checkpoints" / "iter_000002.pt", weights_only=False)
    del old["config"]["model"]["init_action"]
    torch.save(old, run / "checkpoints" / "iter_000002.pt")
    # lr=0: the resumed run must start from exactly the saved parameters and keep them
    resumed = train_from_config(
        fast_config(tmp_path, "dqn", "env.n_agents=2", f"resume={run}", "collector.total_frames=48", "algo.lr=0.0")
    )
    assert resumed["counters"].frames == 48 and resumed["counters"].iterations == 3
    last = find_checkpoint(run)
    assert last.name == "iter_000003.pt"
    after = network_params(last)
    assert all(torch.equal(saved[k], after[k]) for k in saved)
    state = torch.load(last, weights_only=False)
    assert state["counters"]["updates"] == 3 * 2  # the updates counter carried over
    # a finished budget, or a checkpoint of other networks, is refused before any simulation
    with pytest.raises(ConfigError, match="total_frames"):
        train_from_config(fast_config(tmp_path, "dqn", "env.n_agents=2", f"resume={run}", "collector.total_frames=48"))
    with pytest.raises(ConfigError, match="n_agents"):
        train_from_config(fast_config(tmp_path, "dqn", "env.n_agents=3", f"resume={run}"))
    assert not libsumo.simulation.isLoaded()


@pytest.mark.parametrize("algo", ["ppo", "dqn", "sac"])
def test_lr_anneal_falls_linearly_over_the_budget_and_on_resume(tmp_path, algo):
    """algo.lr_anneal=true: each batch's updates use lr x (1 - frames before it / budget),
    also in a resumed run, which does not start again from algo.lr; the rate is logged."""

    def lrs(run: Path) -> dict[str, float]:
        out = {}
        for path in sorted((run / "checkpoints").glob("iter_*.pt")):
            parts = torch.load(path, weights_only=False)["optim"]["parts"].values()
            (lr,) = {g["lr"] for part in parts for g in part["param_groups"]}
            out[path.name] = lr
        return out

    args = ("algo.lr=0.001", "algo.lr_anneal=true")
    run = Path(train_from_config(fast_config(tmp_path, algo, *args))["run_dir"])  # 32 frames
    assert lrs(run) == pytest.approx({"iter_000001.pt": 0.001, "iter_000002.pt": 0.0005})
    train_from_config(fast_config(tmp_path, algo, *args, f"resume={run}", "collector.total_frames=80"))
    # the resumed run's budget is 80 frames, 32 of them before its first batch (the last 3 checkpoints are kept)
    assert lrs(run) == pytest.approx({"iter_000003.pt": 0.0006, "iter_000004.pt": 0.0004, "iter_000005.pt": 0.0002})
    logged = (run / "csv" / "scalars" / "lr.csv").read_text().split()
    assert [float(row.split(",")[1]) for row in logged] == pytest.approx([0.001, 0.0005, 0.0006, 0.0004, 0.0002])


def test_sac_alpha_lr_is_the_temperatures_own_also_on_resume(tmp_path):
    """algo.alpha_lr gives the temperature an Adam step of its own; the networks keep algo.lr."""

    def part_lrs(run: Path) -> dict[str, float]:
        parts = torch.load(find_checkpoint(run), weights_only=False)["optim"]["parts"]
        return {name: part["param_groups"][0]["lr"] for name, part in parts.items()}

    args = ("algo.lr=0.001", "algo.alpha_lr=0.05")
    first = train_from_config(fast_config(tmp_path, "sac", *args))
    run = Path(first["run_dir"])
    assert part_lrs(run) == {"actor": 0.001, "critic": 0.001, "alpha": 0.05}
    train_from_config(fast_config(tmp_path, "sac", *args, f"resume={run}", "collector.total_frames=48"))
    assert part_lrs(run) == {"actor": 0.001, "critic": 0.001, "alpha": 0.05}


def logged_episodes(run: Path, up_to_frames: int | None = None) -> int:
    """The sum of the per-batch episode counts the CSV logger wrote (a row per batch in which
    episodes ended)."""
    rows = [line.split(",") for line in (run / "csv" / "scalars" / "episodes.csv").read_text().splitlines()]
    return int(sum(float(v) for step, v in rows if up_to_frames is None or int(step) <= up_to_frames))


@pytest.mark.parametrize("algo", ["dqn", "sac"])
def test_off_policy_resume_restores_counters_and_buffer_and_reaches_the_budget(tmp_path, algo):
    short = "scenario.params.episode_steps=10"  # episodes end within the 16-frame batches
    first = train_from_config(fast_config(tmp_path, algo, "env.n_agents=2", short))
    run = Path(first["run_dir"])
    saved = torch.load(find_checkpoint(run), weights_only=False)
    assert saved["counters"]["frames"] == 32 and saved["counters"]["iterations"] == 2
    assert saved["counters"]["episodes"] >= 3 and saved["counters"]["episodes"] == logged_episodes(run)
    resumed = train_from_config(
        fast_config(tmp_path, algo, "env.n_agents=2", short, f"resume={run}", "collector.total_frames=64")
    )
    c = resumed["counters"]
    assert (c.frames, c.iterations) == (64, 4)
    assert c.updates == saved["counters"]["updates"] + 2 * 2  # updates_per_batch=2, two more iterations
    # episodes counted on from the checkpoint's, as the CSV logged them batch by batch
    assert c.episodes > saved["counters"]["episodes"] and c.episodes == logged_episodes(run)
    assert logged_episodes(run, up_to_frames=32) == saved["counters"]["episodes"]
    last = torch.load(find_checkpoint(run), weights_only=False)
    assert last["counters"]["frames"] == 64 and last["counters"]["episodes"] == c.episodes
    # the replay buffer came back with the checkpoint: 32 saved + 32 new transitions (capacity 64)
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(64), batch_size=8)
    buffer.load_state_dict(last["buffer"])
    assert len(buffer) == 64


def test_resumed_run_continues_its_wandb_run(tmp_path):
    wandb_on = ("logger=default", "logger.progress_bar=false")
    run = Path(train_from_config(fast_config(tmp_path, "ppo", *wandb_on))["run_dir"])
    run_id = (run / "wandb_run_id").read_text().strip()
    assert run_id
    train_from_config(fast_config(tmp_path, "ppo", *wandb_on, f"resume={run}", "collector.total_frames=48"))
    assert (run / "wandb_run_id").read_text().strip() == run_id
    offline = sorted((run / "wandb").glob("offline-run-*"))
    assert len(offline) == 2, offline  # a folder per session, one run id: `wandb sync` uploads both to that run
    # offline-run-<time>-<id>, with a "-1" after it when both sessions started in the same second
    assert {p.name.split("-")[3] for p in offline} == {run_id}
    # a fresh run in the same folder is a new wandb run
    train_from_config(fast_config(tmp_path, "ppo", *wandb_on))
    assert (run / "wandb_run_id").read_text().strip() != run_id


def test_eval_reads_a_checkpoint(tmp_path, capsys):
    run = Path(train_from_config(fast_config(tmp_path, "ppo", "env.n_agents=2"))["run_dir"])
    capsys.readouterr()
    assert evaluate([f"checkpoint={run / 'checkpoints' / 'iter_000002.pt'}", "episodes=2"]) == 0
    printed = capsys.readouterr().out
    assert "success" in printed and "collision" in printed and "ego_1" in printed
    summary = json.loads((run / "eval.json").read_text())
    assert summary["episodes"] == 2
    for key in ("success", "collision", "off_road", "mean_speed", "route_progress"):
        assert set(summary["per_agent"]) == {"ego_0", "ego_1"} and key in summary["per_agent"]["ego_0"]
    assert (run / "eval_episode.gif").stat().st_size > 0


def test_eval_can_draw_the_actions_from_the_policy_and_repeats_its_draws(tmp_path, capsys):
    """deterministic=false samples each action from the policy, seeded per episode: two runs
    give the same episodes whatever state torch's generator is in, and differ from the most
    likely actions."""
    run = Path(train_from_config(fast_config(tmp_path, "ppo", "env.n_agents=2"))["run_dir"])
    base = [f"checkpoint={run}", "episodes=2", "video=false"]

    def episodes(*extra, out):
        assert evaluate([*base, *extra, f"out={tmp_path / out}"]) == 0
        summary = json.loads((tmp_path / out).read_text())
        return summary, [[a["return"] for a in r["agents"]] for r in summary["results"]]

    capsys.readouterr()
    sampled, first = episodes("deterministic=false", out="a.json")
    assert "actions drawn from the policy" in capsys.readouterr().out
    torch.manual_seed(123)  # the global generator elsewhere: the episodes' own seeds decide the draws
    _, second = episodes("deterministic=false", out="b.json")
    greedy, modes = episodes(out="c.json")
    assert sampled["deterministic"] is False and greedy["deterministic"] is True
    assert first == second  # the same draws
    assert first != modes  # a barely trained policy: its draws are not its modes

    # the draws leave torch's own generator as they found it
    from marl_drive.train import common

    state = common.load_checkpoint(run)
    env = common.spec_env(OmegaConf.create(state["config"]))
    try:
        policy = common.eval_policy(state, env)
        rng = torch.get_rng_state()
        common.run_episodes(env, policy, 1, seed=7, deterministic=False)
        assert torch.equal(torch.get_rng_state(), rng)
    finally:
        env.close()

    # a DQN checkpoint has no distribution to draw from: refused before any episode
    dqn = Path(train_from_config(fast_config(tmp_path / "dqn", "dqn"))["run_dir"])
    capsys.readouterr()
    assert evaluate([f"checkpoint={dqn}", "episodes=1", "deterministic=false"]) == 2
    assert "deterministic=false with a DQN checkpoint" in capsys.readouterr().err


def test_periodic_evaluation_can_draw_the_actions_from_the_policy(tmp_path):
    """eval.deterministic=false: the evaluation process draws its actions as `run_episodes(...,
    deterministic=False)` does, and its eval.json says so; the default takes the modes."""
    from marl_drive.eval.periodic import evaluate_checkpoint
    from marl_drive.train import common

    run = Path(train_from_config(fast_config(tmp_path, "ppo", "env.n_agents=2"))["run_dir"])
    checkpoint = run / "checkpoints" / "iter_000002.pt"
    summaries = {}
    for deterministic in (True, False):
        out = tmp_path / f"eval-{deterministic}"
        out.mkdir()
        own = out / "checkpoint.pt"  # the evaluation removes its own link once loaded
        os.link(checkpoint, own)
        evaluate_checkpoint(str(own), str(out), 2, 10_000, False, False, deterministic)
        summaries[deterministic] = json.loads((out / "eval.json").read_text())
        assert summaries[deterministic]["deterministic"] is deterministic and not own.exists()

    def returns(summary_results):
        return [[a["return"] for a in r["agents"]] for r in summary_results]

    state = common.load_checkpoint(checkpoint)
    env = common.spec_env(OmegaConf.create(state["config"]))
    try:
        policy = common.eval_policy(state, env)
        by_hand, _ = common.run_episodes(env, policy, 2, seed=10_000, deterministic=False)
    finally:
        env.close()
    assert returns(summaries[False]["results"]) == returns(by_hand)
    assert returns(summaries[False]["results"]) != returns(summaries[True]["results"])


def test_batched_scenes_count_every_episode(tmp_path):
    """env.num_envs=2: batches are (num_envs, T); every scene's ended episodes are counted."""
    result = train_from_config(fast_config(tmp_path, "ppo", "env.num_envs=2", "scenario.params.episode_steps=10"))
    c = result["counters"]
    assert c.frames == 32 and c.episodes >= 2 and c.episodes == logged_episodes(Path(result["run_dir"]))


def test_sac_user_term_trains_the_critic_sac_uses(tmp_path):
    """With SAC's own terms weighted 0, only a user term on `modules["qnet"]` sends gradients:
    the Q parameters SACLoss trains (and acts on) must move, from that term alone."""
    zero = "loss.weights={loss_actor: 0.0, loss_qvalue: 0.0, loss_alpha: 0.0}"
    term = "loss.extra_terms=[{target: test_losses.q_value_term, weight: 1.0, name: q}]"
    run = Path(train_from_config(fast_config(tmp_path, "sac", zero, term))["run_dir"])
    first, second = (torch.load(run / "checkpoints" / f"iter_{i:06d}.pt", weights_only=False)["loss"] for i in (1, 2))
    q_keys = [k for k in first if k.startswith("base.qvalue_network_params.")]
    assert q_keys and any(not torch.equal(first[k], second[k]) for k in q_keys)
    actor_keys = [k for k in first if k.startswith("base.actor_network_params.")]
    assert all(torch.equal(first[k], second[k]) for k in actor_keys)  # no other gradient
    assert (run / "csv" / "scalars" / "loss_q.csv").is_file()


@pytest.mark.parametrize("algo", ["ppo", "dqn"])
def test_a_prefetching_run_is_repeatable(tmp_path, algo):
    """collector.prefetch=true overlaps collection and updates, yet the same seed gives the
    same networks, as without it (each batch comes whole from known weights)."""

    def trained(name: str) -> dict:
        cfg = fast_config(
            tmp_path / name,
            algo,
            "env.n_agents=2",
            "collector.isolate=true",
            "collector.prefetch=true",
            "collector.frames_per_batch=100",
            "collector.total_frames=400",
            "seed=5",
        )
        return network_params(find_checkpoint(Path(train_from_config(cfg)["run_dir"])))

    first, second = trained("a"), trained("b")
    assert first.keys() == second.keys()
    assert all(torch.equal(first[k], second[k]) for k in first)


def test_two_collector_workers(tmp_path, monkeypatch):
    from marl_drive.train import common

    seeds, batches = [], []
    env_factory, episode_metrics = common.env_factory, common.episode_metrics

    def recording_factory(cfg, worker=0, *args, **kwargs):
        factory = env_factory(cfg, worker, *args, **kwargs)
        if "seed_offset" in kwargs:  # the collector's envs (spec_env reads specs from another)
            seeds.append((worker, factory.keywords["seed"]))
        return factory

    def recording_metrics(batch):  # the learner's view of each collected batch
        batches.append(batch.clone())
        return episode_metrics(batch)

    monkeypatch.setattr(common, "env_factory", recording_factory)
    monkeypatch.setattr(common, "episode_metrics", recording_metrics)
    cfg = fast_config(
        tmp_path,
        "ppo",
        "env.n_agents=2",
        "collector.workers=2",
        "collector.frames_per_batch=32",
        "collector.total_frames=64",
    )
    result = train_from_config(cfg)
    assert result["counters"].frames == 64 and result["counters"].iterations == 2
    # one env per worker, each with a seed of its own
    assert sorted(w for w, _ in seeds) == [0, 1] and len({s for _, s in seeds}) == 2, seeds
    assert len(batches) == 2
    for batch in batches:
        assert batch.shape == (2, 16)  # (worker, step): 16 frames from each worker's env
        traj = batch["collector", "traj_ids"]
        assert not set(traj[0].tolist()) & set(traj[1].tolist()), "each worker's frames are its own trajectories"
        assert batch["agents", "mask"].any(-1).all(), "every frame of each worker has a live ego"
        # two simulations with different traffic, not one trajectory cut in two or copied
        a, b = (batch["agents", "observation", "neighbors", "features"][w].flatten(1) for w in (0, 1))
        differ = ((a - b).abs().max(-1).values > 1.0).sum()
        assert differ >= 12, f"only {int(differ)} of 16 steps differ between the workers' envs"


@pytest.mark.parametrize(
    "argv, message",
    [
        (["algo=dqn", "env.action=continuous"], "DQN needs discrete"),
        (["algo=a2c"], "unknown algorithm 'a2c'"),
        (["env.n_agent=3"], "'n_agent' not in 'EnvConfig'); did you mean env.n_agents?"),
        (["env.safety=off"], "safety is a setting of the simulator's env: pass it as env.overrides.safety=VALUE"),
        (["+env.safety=off"], "safety is a setting of the simulator's env: pass it as env.overrides.safety=VALUE"),
        (["env.done_on.reached_max_steps=true"], "pass it as env.overrides.done_on.reached_max_steps=VALUE"),
        (["env.seed=3"], "the env's seed comes from the top-level key: seed=N"),
        (["env.overrides.seed=3"], "env.overrides.seed: the training config sets seed itself; give seed=N instead"),
        (["env.overrides.n_agents=3"], "sets n_agents itself; give env.n_agents=VALUE instead"),
        (["env.overrides.reward_terms={}"], "env.overrides.reward_terms: it takes Python functions"),
        (["+algo.gama=0.9"], "'gama' not in 'PPOConfig'; did you mean algo.gamma?"),
        (["algo.gama=0.9"], "'gama' not in 'PPOConfig'); did you mean algo.gamma?"),
        (["algo.lr=fast"], "algo.lr"),
        (["algo.lr=-0.001"], "algo.lr=-0.001: a learning rate must be"),
        (["algo=sac", "algo.alpha_lr=nan"], "algo.alpha_lr=nan"),
        (["+algo.momentum=0.9"], "momentum"),
        (["resume=/no/such/checkpoint.pt"], "does not exist"),
        (["scenario=merge", "scenario.params.densty=3"], "densty"),
        (["algo=ppo", "loss.weights={loss_entopy: 2.0}"], "unknown term(s) ['loss_entopy'] for algo=ppo"),
        (["loss.extra_terms=[{target: marl_drive.losses.examples.keep_lane_bc, wieght: 1}]"], "wieght"),
        (["collector.sync=false", "collector.isolate=false"], "collector.sync=false needs worker processes"),
        (["collector.prefetch=true", "collector.isolate=false"], "collector.prefetch=true needs worker processes"),
        (["collector.prefetch=true", "collector.sync=false"], "collector.sync=true"),
        (["algo=dqn", "eval.every=1", "eval.deterministic=false"], "eval.deterministic=false with algo=dqn"),
        (["algo=ppo", "buffer.prioritized=true"], "buffer.prioritized=true: PPO keeps no replay buffer"),
        (["algo=dqn", "buffer.prioritized=true", "buffer.backend=ray"], "set buffer.backend=local"),
        (["algo=sac", "buffer.prioritized=true", "buffer.beta=2"], "beta within [0, 1]"),
        (["model.init_action=[0.5,0.05,0.0]"], "use env.action=continuous with ppo or sac"),
        (["env.action=continuous", "model.init_action=[0.5,0.05]"], "give 3 numbers, one per action dimension"),
        (["env.action=continuous", "model.init_action=[0.5,-1,0]"], "from [0.0, 0.0, -1.0] to [1.0, 1.0, 1.0]"),
        (["model.action_low=[0,-1,-1]"], "the box of a continuous actor; this run has env.action=lane"),
        (["env.action=continuous", "model.action_low=[0,-1]"], "give 3 finite numbers, one per action dimension"),
        (["env.action=continuous", "model.action_low=[0,0.5,-1]"], "each at most the env's [0.0, 0.0, -1.0]"),
        (["env.action=continuous", "model.action_high=[1,1,0.5]"], "each at least the env's [1.0, 1.0, 1.0]"),
    ],
)
def test_bad_input_is_an_error_before_any_simulation(tmp_path, capsys, argv, message):
    assert cli_main(["train", *argv, f"run_dir={tmp_path / 'run'}", "logger=csv"]) == 2
    assert message in capsys.readouterr().err
    assert not libsumo.simulation.isLoaded()
    assert not (tmp_path / "run").exists()


def test_eval_bad_input(tmp_path, capsys):
    assert cli_main(["eval", f"checkpoint={tmp_path / 'missing.pt'}"]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert cli_main(["eval", "episodes=2"]) == 2
    assert "checkpoint=PATH" in capsys.readouterr().err


def test_scripts_and_cli_share_one_config():
    cfg = compose(
        [
            "algo=sac",
            "env.action=continuous",
            "model.share_params=false",
            "collector.workers=2",
            "collector.frames_per_batch=64",
            "seed=3",
            "run_dir=/tmp/x",
        ]
    )
    assert (cfg.algo.name, cfg.model.share_params, cfg.collector.workers, cfg.seed) == ("sac", False, 2, 3)
    with pytest.raises(ConfigError, match="this script trains dqn"):
        compose(["algo=ppo"], algo="dqn")

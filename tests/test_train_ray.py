"""Training on Ray: a real local Ray cluster (a head and a second node, each with its own
raylet, on loopback) runs the collection workers as actors. PPO trains through it, the
learner's weights reach the actors after each update (the actions of the next batch come
from the new weights; the actors' parameters equal the learner's; they go through Ray's object
store, without TorchRL's deprecated weight updaters), DQN keeps its replay buffer in a Ray
actor, and a SIGKILLed actor is replaced while the run reaches its frame budget."""

from __future__ import annotations

import os
import signal
import threading
import time
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

ray = pytest.importorskip("ray")
# TorchRL's own modules define its deprecated WeightUpdaterBase classes, and each definition
# warns once, when the module is imported: import them here, so that the warnings a run
# records are the run's own
import torchrl.collectors.distributed  # noqa: E402, F401
from ray.cluster_utils import Cluster  # noqa: E402

from marl_drive.collectors import make_collector  # noqa: E402
from marl_drive.models import stochastic_actor  # noqa: E402
from marl_drive.train import (  # noqa: E402
    ConfigError,
    common,
    compose,
    train_from_config,
)
from procs import descends_from, processes  # noqa: E402
from test_train_algorithms import assert_parameters_moved, fast_config  # noqa: E402

LOG_PROB = ("agents", "action_log_prob")
pytestmark = pytest.mark.ray


@pytest.fixture(scope="module")
def cluster():
    """A head node and one more node, one CPU each: two actors land on two raylets."""
    c = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
    try:
        c.add_node(num_cpus=1)
        c.wait_for_nodes()
        yield c
    finally:
        if ray.is_initialized():
            ray.shutdown()
        c.shutdown()


def on_ray(cluster, *extra):
    return ["collector.backend=ray", f"ray.address={cluster.address}", "collector.workers=2", *extra]


def collector_pids() -> list[int]:
    """Processes of this test process's collection actors (Ray names them `ray::Collector...`):
    the actors of the clusters this process starts are children of their raylets, which are
    its children. Actors of another pytest process (an xdist worker) are not counted."""
    me = os.getpid()
    return [pid for pid, _, argv in processes() if argv[0].startswith("ray::Collector") and descends_from(pid, me)]


def actors_gone(timeout: float = 60.0) -> bool:
    """Whether the collection actors' processes exit within `timeout` seconds: `ray.kill` only
    asks the actor's node to stop it, and on a loaded machine its process lingers a while."""
    deadline = time.monotonic() + timeout
    while collector_pids():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.2)
    return True


def weight_sync_warnings(recorded) -> list[str]:
    """TorchRL's warnings about how weights reach the workers: a deprecated WeightUpdaterBase
    (the old RayWeightUpdater, or a subclass of it), or a RayCollector iterating before its
    weight sync scheme was connected."""
    return [
        f"{w.category.__name__}: {w.message}"
        for w in recorded
        if "WeightUpdaterBase" in str(w.message) or "weight synchronization" in str(w.message)
    ]


def test_ppo_trains_through_a_ray_cluster(tmp_path, cluster, recwarn):
    cfg = fast_config(tmp_path, "ppo", "env.n_agents=2", *on_ray(cluster))
    result = train_from_config(cfg)
    assert not weight_sync_warnings(recwarn.list)
    assert result["counters"].frames == 32 and result["counters"].iterations == 2
    assert result["counters"].worker_restarts == 0
    assert_parameters_moved(Path(result["run_dir"]))
    assert not ray.is_initialized(), "the run should leave the cluster it joined"
    assert actors_gone(), f"the run should stop its actors, still running: {collector_pids()}"


def test_a_run_without_an_address_starts_a_ray_instance_of_its_own(tmp_path, cluster, monkeypatch):
    """No ray.address and no $RAY_ADDRESS: the run starts its own local instance, even with
    another cluster running on this machine (which Ray would otherwise join, refusing the
    run's num_cpus), and leaves it at the end; the other cluster goes on."""
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    joined = []
    init = ray.init

    def recording_init(**kwargs):
        out = init(**kwargs)
        joined.append(ray.get_runtime_context().gcs_address)
        return out

    monkeypatch.setattr(ray, "init", recording_init)
    cfg = fast_config(tmp_path, "ppo", "collector.backend=ray", "collector.workers=1", "ray.num_cpus=1")
    result = train_from_config(cfg)
    assert result["counters"].frames == 32
    assert len(joined) == 1 and joined[0] != cluster.address, (joined, cluster.address)
    assert not ray.is_initialized()
    ray.init(address=cluster.address)  # the other cluster still runs
    try:
        assert ray.cluster_resources()["CPU"] == 2
    finally:
        ray.shutdown()


@pytest.mark.parametrize("backend", ["ray", "local"])
def test_weights_reach_the_workers_after_each_update(tmp_path, cluster, backend):
    extra = on_ray(cluster) if backend == "ray" else ["collector.workers=2"]
    cfg = compose(
        [
            "algo=ppo",
            "scenario=loop",
            "env.n_agents=2",
            "model=small",
            "logger=csv",
            "collector.frames_per_batch=32",
            "collector.total_frames=96",
            f"run_dir={tmp_path}",
            *extra,
        ]
    )
    env = common.spec_env(cfg)
    actor = stochastic_actor(env, common.model_config(cfg))
    env.close()
    collector = make_collector(cfg, common.worker_envs(cfg), actor, common.Counters())
    try:
        versions = []
        for batch in collector:
            data = batch.reshape(-1)
            with torch.no_grad():
                # the log-probs the workers recorded, against the learner's current actor
                recorded = data.get(LOG_PROB)
                replayed = actor.get_dist(data.exclude(LOG_PROB)).log_prob(data.get(("agents", "action")))
            live = data.get(common.MASK)
            versions.append(torch.allclose(recorded[live], replayed[live], atol=1e-4))
            with torch.no_grad():  # a large update: the next batch must come from these weights
                for p in actor.parameters():
                    p.add_(torch.randn_like(p) * 0.5)
            collector.update_policy_weights_()
    finally:
        collector.shutdown()
    assert versions == [True, True, True], "a batch was collected with stale weights"


def test_the_actors_policy_weights_equal_the_learners_after_an_update(tmp_path, cluster):
    cfg = compose(
        [
            "algo=ppo",
            "scenario=loop",
            "env.n_agents=2",
            "model=small",
            "logger=csv",
            "collector.frames_per_batch=32",
            "collector.total_frames=64",
            f"run_dir={tmp_path}",
            *on_ray(cluster),
        ]
    )
    env = common.spec_env(cfg)
    actor = stochastic_actor(env, common.model_config(cfg))
    env.close()
    collector = make_collector(cfg, common.worker_envs(cfg), actor, common.Counters())
    try:
        ray_collector = collector.collector  # TorchRL's RayCollector, under the supervisor

        def actors_weights() -> list[TensorDict]:
            return [TensorDict.from_module(p).data for p in ray_collector.get_distant_attr("policy")]

        learner = TensorDict.from_module(actor).data
        before = actors_weights()
        assert len(before) == 2 and all((w == learner).all() for w in before), "actors built with other weights"
        with torch.no_grad():
            for p in actor.parameters():
                p.add_(torch.randn_like(p))
        assert not any((w == learner).all() for w in actors_weights()), "an actor shares the learner's tensors"
        collector.update_policy_weights_()
        after = actors_weights()
        for w in after:
            assert set(w.keys(True, True)) == set(learner.keys(True, True))
            assert (w == learner).all(), "an actor's policy differs from the learner's after update_policy_weights_"
        # through the object store: no torch.distributed group, whose rendezvous actor
        # TorchRL's RayWeightSyncScheme names torchrl_weight_sync_*
        named = [a["name"] if isinstance(a, dict) else a for a in ray.util.list_named_actors(all_namespaces=True)]
        assert not [n for n in named if n.startswith("torchrl_weight_sync")], named
    finally:
        collector.shutdown()


def test_dqn_replay_buffer_on_ray_and_a_killed_actor_is_replaced(tmp_path, cluster):
    fpb, budget = 16, 16 * 6
    cfg = fast_config(
        tmp_path,
        "dqn",
        "env.n_agents=2",
        *on_ray(cluster),
        "buffer.backend=ray",
        f"collector.frames_per_batch={fpb}",
        f"collector.total_frames={budget}",
    )
    killed = []

    def kill_one_actor_after_the_second_checkpoint():
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline:
            if (tmp_path / "run" / "checkpoints" / "iter_000002.pt").exists() and collector_pids():
                pid = collector_pids()[0]
                os.kill(pid, signal.SIGKILL)
                killed.append(pid)
                return
            time.sleep(0.05)

    killer = threading.Thread(target=kill_one_actor_after_the_second_checkpoint, daemon=True)
    killer.start()
    result = train_from_config(cfg)
    killer.join(timeout=5)
    assert killed, "no actor was killed"
    counters = result["counters"]
    assert counters.frames == budget and counters.worker_restarts >= 1
    state = common.load_checkpoint(result["run_dir"])
    assert state["counters"]["worker_restarts"] == counters.worker_restarts
    # the buffer came back from its actor: every delivered frame written to it (the batch the
    # killed actor was collecting dropped), the newest buffer_size of them kept
    buffer = state["buffer"]
    assert buffer["_writer"]["_write_count"] == counters.frames == budget
    assert buffer["_storage"]["_len"] == min(budget, cfg.algo.buffer_size)
    restarts = (Path(result["run_dir"]) / "csv" / "scalars" / "worker_restarts.csv").read_text().splitlines()
    assert float(restarts[-1].split(",")[1]) >= 1


@pytest.fixture
def own_zoo(tmp_path, monkeypatch):
    """A zoo folder of the test's own ($MARL_DRIVE_ZOO); registrations made by a test are undone."""
    from marl_drive import zoo
    from marl_drive.zoo import registry

    folder = tmp_path / "zoo"
    monkeypatch.setenv("MARL_DRIVE_ZOO", str(folder))
    zoo.names()
    monkeypatch.setattr(registry, "_SPECS", dict(registry._SPECS))
    return folder


def test_frozen_zoo_agents_reach_the_actors(tmp_path, cluster, own_zoo):
    from marl_drive.zoo.frozen import freeze

    source = train_from_config(fast_config(tmp_path / "source", "ppo", "env.n_agents=2"))
    freeze(source["run_dir"], "ppo_ray-v0")  # into $MARL_DRIVE_ZOO, which the actors are given
    cfg = fast_config(
        tmp_path,
        "ppo",
        "env.n_agents=2",
        *on_ray(cluster),
        "env.overrides={social_agents: [{agent: ppo_ray-v0, count: 1}]}",
    )
    result = train_from_config(cfg)
    assert result["counters"].frames == 32 and result["counters"].worker_restarts == 0
    assert result["social_driven_per_step"] >= 1.0  # the actors' envs drove the frozen agent's vehicle


def test_an_actor_that_cannot_build_its_env_is_a_configuration_error_at_once(tmp_path, cluster, own_zoo, capfd):
    import numpy as np

    from marl_drive import zoo

    @zoo.register("learner_only-v0", actions="lane")  # known here, unknown in the actors' processes
    class LearnerOnly(zoo.ZooAgent):
        def act(self, obs):
            return np.zeros(zoo.batch_size(obs), np.int64)

    cfg = fast_config(
        tmp_path,
        "ppo",
        "env.n_agents=2",
        *on_ray(cluster),
        "env.overrides={social_agents: [{agent: learner_only-v0, count: 1}]}",
    )
    with pytest.raises(
        ConfigError,
        match=r"collection worker \(Ray actor\) could not build its env: ValueError: "
        r"social_agents\[0\].agent: unknown zoo agent 'learner_only-v0'",
    ):
        train_from_config(cfg)
    # at once: no actor was restarted (a retry would print it) before the error
    assert "worker restart" not in capfd.readouterr().err, "a configuration error was taken for a worker death"
    assert not ray.is_initialized()
    assert actors_gone()


def test_a_run_that_fails_before_collecting_leaves_ray(tmp_path, cluster):
    cfg = fast_config(
        tmp_path, "dqn", "env.n_agents=2", *on_ray(cluster), "buffer.backend=ray", f"resume={tmp_path / 'missing.pt'}"
    )
    with pytest.raises(FileNotFoundError):
        train_from_config(cfg)  # the buffer actor connected to Ray, then the resume failed
    assert not ray.is_initialized()


def test_each_actor_can_step_several_envs(tmp_path, cluster):
    cfg = fast_config(
        tmp_path,
        "ppo",
        "env.n_agents=2",
        *on_ray(cluster),
        "collector.workers=1",
        "ray.envs_per_worker=2",
        "collector.frames_per_batch=32",
        "collector.total_frames=64",
    )
    result = train_from_config(cfg)
    assert result["counters"].frames == 64 and result["counters"].worker_restarts == 0
    assert_parameters_moved(Path(result["run_dir"]))
    assert actors_gone()
    # the actor's two env processes share one factory, yet each has seeds of its own
    env = common.spec_env(cfg)
    actor = stochastic_actor(env, common.model_config(cfg))
    env.close()
    collector = make_collector(cfg, common.worker_envs(cfg), actor, common.Counters())
    try:
        batch = next(iter(collector))
    finally:
        collector.shutdown()
    assert batch.shape == (1, 2, 16), batch.shape  # (actor, env process, step)
    ego = batch.get(("next", "agents", "observation", "ego"))
    assert not torch.equal(ego[0, 0], ego[0, 1]), "the two env processes collected the same trajectory"


def test_more_actors_than_the_cluster_has_room_for_is_an_error(tmp_path, cluster):
    # two one-CPU nodes, three one-CPU actors: Ray would queue the third for ever
    cfg = fast_config(
        tmp_path,
        "ppo",
        "env.n_agents=2",
        *on_ray(cluster),
        "collector.workers=3",
        "collector.frames_per_batch=48",
        "ray.start_timeout_s=2",
    )
    with pytest.raises(ConfigError, match=r"cluster has 2 CPUs in all.*actors need 3 CPUs.*collector.workers=3"):
        train_from_config(cfg)
    assert not ray.is_initialized()
    assert not collector_pids(), "no actor should have been started"


def test_bad_ray_settings_are_errors_before_any_simulation(tmp_path):
    with pytest.raises(ConfigError, match="collector.backend='slurm'"):
        compose(["collector.backend=slurm"])
    with pytest.raises(ConfigError, match="PPO keeps no replay buffer"):
        compose(["algo=ppo", "buffer.backend=ray"])
    with pytest.raises(ConfigError, match="multiple of collector.workers x ray.envs_per_worker"):
        compose(
            ["collector.backend=ray", "collector.workers=2", "ray.envs_per_worker=3", "collector.frames_per_batch=32"]
        )
    with pytest.raises(ConfigError, match="ray.start_timeout_s=0"):
        compose(["collector.backend=ray", "ray.start_timeout_s=0"])


def test_ray_missing_is_a_clear_error(monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError, as when not installed
    with pytest.raises(ConfigError, match=r'needs Ray.*pip install "marl_drive\[ray\]"'):
        compose(["collector.backend=ray"])

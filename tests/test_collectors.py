"""Collection (`marl_drive.collectors`): batched scenes with partial resets through each
backend give exactly the frames of a rollout done by hand, and the TorchRL internals the
package relies on (collectors/internals.py, and the WeightSyncScheme extension points that
collectors/ray.py implements) are still there."""

from __future__ import annotations

import inspect
import multiprocessing
import sys

import pytest
import torch
from tensordict import TensorDict

from marl_drive import models
from marl_drive.collectors import make_collector
from marl_drive.envs.torchrl_env import GROUP
from marl_drive.train import common
from marl_drive.train.config import compose


def test_the_torchrl_internals_relied_on_are_there():
    """If a TorchRL upgrade changes one of these, supervision of worker processes breaks:
    see marl_drive/collectors/internals.py."""
    from torchrl.collectors import (
        MultiSyncCollector,
        _multi_base,  # noqa: F401 - where the multi-process loop lives
    )

    params = inspect.signature(MultiSyncCollector.shutdown).parameters
    assert {"timeout", "raise_on_error"} <= set(params)
    source = inspect.getsource(inspect.getmodule(MultiSyncCollector.__mro__[1]))
    assert "self.procs" in source  # the worker processes
    proc = multiprocessing.get_context("spawn").Process(target=print)
    assert hasattr(proc, "_closed")  # set once TorchRL closes the processes


def test_the_torchrl_weight_sync_protocol_the_ray_scheme_relies_on(monkeypatch):
    """marl_drive/collectors/ray.py's ObjectStoreWeightSync implements TorchRL's WeightSyncScheme
    through its subclass hooks (`_init_on_sender_impl`, `_init_on_receiver_impl`,
    `_register_worker_sender`, `prepare_weights`, transports with `send_weights_async` and
    `wait_ack`), called the way RayCollector calls them. If a TorchRL upgrade changes that
    protocol, weights stop reaching the Ray actors: this fails first, without a Ray cluster
    (Ray's put/get and the actor handles are stand-ins that record the calls)."""
    ray = pytest.importorskip("ray")
    import pickle

    from torchrl.collectors.distributed import RayCollector
    from torchrl.weight_update import WeightSyncScheme

    from marl_drive.collectors.ray import ObjectStoreWeightSync, _object_store_weights

    assert {"weight_sync_schemes", "weight_updater"} <= set(inspect.signature(RayCollector.__init__).parameters)
    assert isinstance(RayCollector.remote_collectors, property)
    hooks = {"_init_on_sender_impl", "_init_on_receiver_impl", "prepare_weights", "create_transport"}
    assert hooks <= set(vars(WeightSyncScheme)), hooks - set(vars(WeightSyncScheme))
    assert {"worker_idx", "transport"} <= set(inspect.signature(WeightSyncScheme._register_worker_sender).parameters)

    events = []
    monkeypatch.setattr(ray, "put", lambda value: events.append(("put", value)) or "ref")
    monkeypatch.setattr(ray, "get", lambda ref: events.append(("get", ref)))

    class Method:
        def __init__(self, actor):
            self.actor = actor

        def remote(self, *args, **kwargs):
            events.append((self.actor, args, kwargs))
            return f"done {self.actor}"

    class FakeActorHandle:  # a Ray actor handle: handle.method.remote(...)
        def __init__(self, name):
            self.update_policy_weights_ = Method(name)

    policy = torch.nn.Linear(2, 1)
    scheme = _object_store_weights()
    assert isinstance(scheme, ObjectStoreWeightSync) and isinstance(scheme, WeightSyncScheme)
    actors = [FakeActorHandle("a0"), FakeActorHandle("a1")]
    # as RayCollector.__init__ does (its context: the collector)
    scheme.init_on_sender(model_id="policy", remote_collectors=actors, model=policy, context=None)
    scheme.connect()  # as its first update_policy_weights_ does
    assert not events, "connecting sent something"
    scheme.send(weights=TensorDict.from_module(policy))
    (put, value), *rest = events
    assert put == "put", events
    assert not isinstance(value["weight"], torch.nn.Parameter) and torch.equal(value["weight"], policy.weight)
    assert rest == [
        ("a0", ("ref",), {"model_id": "policy"}),
        ("a1", ("ref",), {"model_id": "policy"}),
        ("get", "done a0"),
        ("get", "done a1"),
    ], "one put, every actor called, then every call waited for"
    # the copy each actor gets (RayCollector: register_scheme_receiver) leaves the handles behind,
    # and is pickled by reference to marl_drive.collectors.ray
    blob = pickle.dumps(scheme)
    assert b"FakeActorHandle" not in blob
    copy = pickle.loads(blob)
    assert type(copy) is ObjectStoreWeightSync
    copy.init_on_receiver(model_id="policy", context=None, worker_idx=1)
    copy.connect(worker_idx=1)
    assert copy.worker_idx == 1 and copy.receive() is None


class ConstantPolicy(torch.nn.Module):
    """Action 0 (keep lane) for every slot: deterministic, so any backend's frames can be
    compared with a rollout by hand. (A module: worker processes share its weights.)"""

    def __init__(self):
        super().__init__()
        self.unused = torch.nn.Parameter(torch.zeros(1))

    def forward(self, td):
        shape = td.get((GROUP, "mask")).shape
        td.set((GROUP, "action"), torch.zeros(shape, dtype=torch.int64))
        return td


def _by_hand(cfg, steps: int, worker: int = 0) -> TensorDict:
    env = common.worker_envs(cfg)(worker, seed_offset=0)()
    policy = ConstantPolicy()
    try:
        td = env.reset()
        out = []
        for _ in range(steps):
            td, nxt = env.step_and_maybe_reset(policy(td))
            out.append(td.clone())
            td = nxt
        return torch.stack(out, -1)  # (scenes, T) like a collector's batch
    finally:
        env.close()


KEYS = [
    (GROUP, "observation", "ego"),
    (GROUP, "mask"),
    ("next", GROUP, "reward"),
    ("next", GROUP, "mask"),
    ("next", "done"),
    ("next", GROUP, "info", "episode_return"),
]


WHERE = {
    "in_learner": ["collector.isolate=false"],
    "worker_process": ["collector.isolate=true"],
    "worker_process_async": ["collector.isolate=true", "collector.sync=false"],
    "two_workers": ["collector.workers=2"],
    "ray": ["collector.backend=ray", "collector.workers=2", "ray.num_cpus=2"],
}


@pytest.mark.parametrize(
    "where",
    [
        "in_learner",
        "worker_process",
        "worker_process_async",
        pytest.param("two_workers", marks=pytest.mark.slow),
        pytest.param("ray", marks=[pytest.mark.slow, pytest.mark.ray]),
    ],
)
def test_collection_of_scenes_matches_a_rollout_by_hand(tmp_path, where):
    """Each backend's batch of 3 scenes, with partial resets, holds exactly the frames of
    each worker's env driven by hand (same seeds, a deterministic policy)."""
    if where == "ray":  # the actors unpickle the test's policy class by value
        cloudpickle = pytest.importorskip("ray.cloudpickle")
        cloudpickle.register_pickle_by_value(sys.modules[__name__])
    steps, scenes = 40, 3
    workers = 2 if where in ("two_workers", "ray") else 1
    cfg = compose(
        [
            "algo=ppo",
            "scenario=loop",
            "env.n_agents=2",
            f"env.num_envs={scenes}",
            f"collector.frames_per_batch={steps * scenes * workers}",
            f"collector.total_frames={steps * scenes * workers}",
            *WHERE[where],
            "scenario.params.episode_steps=15",
            "env.overrides={safety: 'off'}",
            f"run_dir={tmp_path}",
        ]
    )
    collector = make_collector(cfg, common.worker_envs(cfg), ConstantPolicy(), common.Counters())
    try:
        (batch,) = list(collector)
    finally:
        collector.shutdown()
    batch = batch.reshape(workers, scenes, steps)  # (worker, scene, step)
    assert int(batch["next", "done"].sum()) >= workers * scenes * 2  # every scene ended and restarted alone
    for w in range(workers):
        expected = _by_hand(cfg, steps, worker=w)
        for key in KEYS:
            assert torch.equal(batch[w][key], expected[key]), (w, key)


def test_prefetched_batches_each_come_whole_from_the_weights_of_the_iteration_before(tmp_path):
    """collector.prefetch=true: the worker collects batch k+1 while the learner works on batch
    k. Here the learner's "update" rewrites the actor's weights in place several times, as
    optimiser steps do, while the worker is collecting; each batch's logits must still come
    from one set of weights: batch 0 and 1 from the first weights, batch k from the weights
    sent after batch k-1 (weights that a worker read in place, or took in the middle of a
    batch, would give logits of none of them). A batch handed to the learner is not written
    to while the next one is collected."""
    from marl_drive.train.ppo import networks_and_loss

    cfg = compose(
        [
            "algo=ppo",
            "scenario=loop",
            "env.n_agents=2",
            "env.num_envs=2",
            "collector.frames_per_batch=200",  # the worker is still collecting when the "update" ends
            "collector.total_frames=800",
            "collector.isolate=true",
            "collector.prefetch=true",
            "env.overrides={safety: 'off'}",
            f"run_dir={tmp_path}",
        ]
    )
    common.setup_torch(cfg)
    actor, *_ = networks_and_loss(cfg)
    params = TensorDict.from_module(actor)
    sent = [params.clone()]  # the weights each batch should come from: W0 for batches 0 and 1
    collector = make_collector(cfg, common.worker_envs(cfg), models.collection_policy(actor), common.Counters())
    batches, previous = 0, None
    try:
        for k, batch in enumerate(collector):
            if previous is not None:  # the batch the learner had stays as it came, the next one collected meanwhile
                assert (previous[0] == previous[1]).all(), f"batch {k - 1} changed while batch {k} was collected"
            previous = (batch, batch.clone())
            expected = sent[max(k - 1, 0)]
            obs = batch.select((GROUP, "observation")).clone()
            with torch.no_grad(), expected.to_module(actor):
                logits = actor(obs).get((GROUP, "logits"))
            live = batch.get((GROUP, "mask"))
            assert live.any()
            torch.testing.assert_close(logits[live], batch.get((GROUP, "logits"))[live], msg=f"batch {k}")
            for _ in range(5):  # an "update" made of in-place steps while the next batch is collected
                with torch.no_grad():
                    for p in actor.parameters():
                        p.add_(0.05 * torch.randn_like(p))
            collector.update_policy_weights_()  # sent at once, these would reach the batch being collected
            sent.append(params.clone())
            batches += 1
    finally:
        collector.shutdown()
    assert batches == 4

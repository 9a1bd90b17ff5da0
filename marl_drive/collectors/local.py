"""Collection on this machine: in the learner's process, or in worker processes (one SUMO
each) that share the learner's weights without acknowledgements (prefetching workers keep a
copy of their own, replaced with an acknowledgement between batches)."""

from __future__ import annotations

import torch
from omegaconf import DictConfig

SUB_ENV_SEED_STRIDE = 1_000_003  # a prime far above the worker (1000 x k) and restart (7919 x k) offsets


def seeding_worker(factory, seed: int, sub_env: int = 0):
    """In a collection worker: seed its torch RNG (the policy's action sampling) with its
    env's seed, then build the env. A new process otherwise starts from a random seed, and
    the same config would not give the same run twice. `sub_env` tells apart the env
    processes of one Ray actor (ray.envs_per_worker), which share a factory."""
    seed += SUB_ENV_SEED_STRIDE * sub_env
    torch.manual_seed(seed)
    return factory(seed=seed)


def collects_in_learner(cfg: DictConfig) -> bool:
    """Whether the learner's own process steps the env (one local worker, collector.isolate=false)."""
    c = cfg.collector
    return c.backend == "local" and c.workers == 1 and not c.isolate


def local_collector(cfg: DictConfig, factories: list, policy, *, frames: int, random_frames: int | None):
    """TorchRL Collector on this machine: a MultiSyncCollector whose worker processes share
    the learner's weights without acknowledgements (an acknowledgement from a dead worker
    would be waited for without end); in this process for one worker with
    collector.isolate=false. With collector.prefetch the workers keep their own copy of the
    weights, replaced when the learner sends them, and each send is acknowledged (TorchRL's
    atomic shared-memory scheme, whose waits time out for a dead worker)."""
    from torchrl.collectors import Collector
    from torchrl.weight_update import SharedMemWeightSyncScheme

    common = dict(
        frames_per_batch=cfg.collector.frames_per_batch,
        total_frames=frames,
        init_random_frames=random_frames,
        auto_register_policy_transforms=False,
    )
    if collects_in_learner(cfg):
        return Collector(factories[0], policy, **common)
    if cfg.collector.prefetch:
        # the workers collect while the learner trains: they keep a copy of their own, replaced only when
        # the learner sends (between two batches, see SupervisedCollector), and each send waits for every
        # worker's acknowledgement (TorchRL gives a dead worker WEIGHT_SYNC_TIMEOUT seconds, then goes on)
        scheme = SharedMemWeightSyncScheme(atomic=True, sync=True)
    else:  # the workers read the learner's weights in place: they are idle while it updates them
        scheme = SharedMemWeightSyncScheme(atomic=False, sync=False)
    return Collector(
        factories,
        policy,
        num_collectors=len(factories),
        sync=bool(cfg.collector.sync),
        backend_options={"weight_sync_schemes": {"policy": scheme}},
        **common,
    )

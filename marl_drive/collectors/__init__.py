"""Collection: TorchRL's collectors underneath, on this machine (the learner's process, or
worker processes) or on Ray actors, supervised so that a dead worker is replaced instead of
killing the run. `make_collector` is the one entry point the training scripts use.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

from omegaconf import DictConfig

from ..errors import ConfigError
from .local import SUB_ENV_SEED_STRIDE, collects_in_learner, local_collector, seeding_worker
from .supervised import SupervisedCollector, WorkerFault

__all__ = [
    "SUB_ENV_SEED_STRIDE",
    "SupervisedCollector",
    "WorkerFault",
    "collects_in_learner",
    "make_collector",
    "replay_buffer",
    "update_priorities",
]

RESTART_SEED_STRIDE = 7919  # seed offset of each generation of replacement workers


def make_collector(cfg: DictConfig, env_factory: Callable, policy, counters, init_random_frames: int = 0):
    """Collection for the frames still to do, supervised (`SupervisedCollector`): in k worker
    processes (collector.workers=k), in k Ray actors (collector.backend=ray), or in this
    process (one worker, collector.isolate=false). Dead workers are replaced.

    env_factory(worker, seed_offset=...) gives worker `worker`'s picklable env factory (a
    `functools.partial` with a `seed` keyword); `counters` is the run's progress (`frames`,
    `iterations` read; `worker_restarts` counted up)."""
    c = cfg.collector
    remaining = c.total_frames - counters.frames
    if remaining <= 0:
        raise ConfigError(
            f"the resumed run already has {counters.frames} frames, collector.total_frames="
            f"{c.total_frames}: raise collector.total_frames to train further"
        )
    uses_ray = "ray" in (c.backend, cfg.buffer.backend)
    if uses_ray:
        from .ray import init_ray

        init_ray(cfg)

    def build(frames: int, random_frames: int | None, generation: int):
        # a resumed run, and each set of replacement workers, starts new episodes with seeds of its own
        offset = counters.iterations + RESTART_SEED_STRIDE * generation
        factories = [env_factory(w, seed_offset=offset) for w in range(c.workers)]
        if not collects_in_learner(cfg):  # the factories run in worker processes
            worker = seeding_worker
            if c.backend == "ray":
                from .ray import building_worker as worker
            factories = [functools.partial(worker, f, int(f.keywords["seed"])) for f in factories]
        frames = max(frames, c.frames_per_batch)
        if c.backend == "ray":
            from .ray import ray_collector

            return ray_collector(
                cfg, factories, policy, frames=frames, random_frames=random_frames, check_room=generation == 0
            )  # replacements wait for Ray as Ray does
        return local_collector(cfg, factories, policy, frames=frames, random_frames=random_frames)

    def on_restart(reason: str) -> None:
        counters.worker_restarts += 1

    try:
        collector = SupervisedCollector(
            build,
            total_frames=remaining,
            random_frames=init_random_frames - counters.frames,
            max_restarts=c.max_worker_restarts,
            on_restart=on_restart,
            backend=c.backend,
            prefetch=bool(c.prefetch),
        )
    except BaseException:
        if uses_ray:  # no collector to shut down: leave the Ray instance joined above
            from .ray import disconnect

            disconnect()
        raise
    if uses_ray:
        from .ray import disconnect

        shutdown = collector.shutdown

        def shutdown_and_disconnect() -> None:
            try:
                shutdown()
            finally:
                disconnect()

        collector.shutdown = shutdown_and_disconnect
    return collector


def replay_buffer(cfg: DictConfig, size: int, batch_size: int):
    """The off-policy replay buffer: with the learner (buffer.backend=local) or in a Ray actor.
    With buffer.prioritized, transitions (one step of one scene each) are drawn in proportion
    to priority^alpha (`ProportionalSampler`), a transition's priority being the largest TD
    error of its live egos (`update_priorities`), and the losses weight them by importance."""
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

    b = cfg.buffer
    if b.backend == "ray":
        from . import ray

        ray.init_ray(cfg)
        return ray.replay_buffer(size, batch_size, b.num_cpus)
    sampler = None
    if b.get("prioritized", False):
        from .prioritized import ProportionalSampler

        sampler = ProportionalSampler(size, alpha=float(b.alpha), beta=float(b.beta), seed=int(cfg.seed))
    return TensorDictReplayBuffer(storage=LazyTensorStorage(size), batch_size=batch_size, sampler=sampler)


def update_priorities(buffer, sample, squared: bool = False) -> None:
    """After a loss on `sample` (drawn from a prioritised `buffer`): the new priorities of its
    transitions, the largest absolute TD error among each one's live egos (TorchRL's DQN and
    SAC losses write the errors to "td_error", DQN's squared: `squared=True` takes its root;
    finished or absent egos are masked out of the loss and their errors mean nothing). A
    uniform buffer is left alone."""
    import torch

    from .prioritized import ProportionalSampler

    sampler = getattr(buffer, "sampler", None)
    if not isinstance(sampler, ProportionalSampler):
        return
    error = sample.get("td_error").detach().abs()
    if squared:
        error = error.sqrt()
    live = sample.get(("agents", "mask"))
    error = error.reshape(live.shape + (-1,)).amax(-1)  # (batch, agents)
    error = torch.where(live, error, torch.zeros_like(error))  # (a masked ego's error may be nan)
    sampler.update_priority(sample.get("index"), error.reshape(error.shape[0], -1).amax(-1))

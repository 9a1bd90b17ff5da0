"""Ray for training: connect to (or start) a Ray instance, collection workers as Ray actors
through TorchRL's RayCollector, and the replay buffer in a Ray actor (TorchRL's
RayReplayBuffer). Ray is an optional dependency: `pip install "marl_drive[ray]"`.
"""

from __future__ import annotations

import functools
import gc
import os
import sys

from omegaconf import DictConfig

from ..errors import ConfigError

INSTALL = 'pip install "marl_drive[ray]"  (or: pip install "ray>=2.40,<3")'
# variables the actors need to see what this process sees (scenario cache, SUMO home, the
# zoo folder of frozen agents); the files they name must be there on every node
FORWARDED_ENV = ("MARL_DRIVE_CACHE", "MARL_DRIVE_ZOO", "SUMO_HOME")


def require_ray(why: str) -> None:
    try:
        import ray  # noqa: F401
    except ImportError:
        raise ConfigError(f"{why} needs Ray, which is not installed; install it with: {INSTALL}") from None


_connected_here = False  # this module connected (and disconnects at the end of training)


def init_ray(cfg: DictConfig) -> None:
    """Join `ray.address` (or the cluster $RAY_ADDRESS names, Ray's own convention), or
    start a local Ray instance of this run's own if neither is set; nothing if this
    process is connected already (a caller's own `ray.init`)."""
    global _connected_here
    require_ray(f"collector.backend={cfg.collector.backend}, buffer.backend={cfg.buffer.backend}")
    import ray

    if ray.is_initialized():
        return
    r = cfg.ray
    env_vars = {k: os.environ[k] for k in FORWARDED_ENV if k in os.environ}
    kwargs = dict(
        address=r.address,
        include_dashboard=False,
        log_to_driver=r.log_to_driver,
        logging_level="warning",
        runtime_env={"env_vars": env_vars} if env_vars else None,
    )
    if r.address is None and not os.environ.get("RAY_ADDRESS"):
        # a Ray instance of this run's own: "local", for without an address Ray joins the
        # newest instance another process started on this machine (and refuses num_cpus)
        kwargs["address"] = "local"
        kwargs["num_cpus"] = r.num_cpus
        kwargs["num_gpus"] = 0 if r.num_gpus_per_worker == 0 else None
    try:
        ray.init(**kwargs)
    except ConnectionError as exc:
        if r.address is None:  # the address came from the environment
            raise ConfigError(
                f"$RAY_ADDRESS={os.environ.get('RAY_ADDRESS')!r}: cannot join that Ray cluster ({exc}); "
                "start it, or unset RAY_ADDRESS to start a local Ray instance for this run"
            ) from None
        raise ConfigError(
            f"ray.address={r.address!r}: cannot join that Ray cluster ({exc}); start it with "
            "`ray start --head --port=PORT` and give ray.address=HEAD_IP:PORT"
        ) from None
    _connected_here = True


def disconnect() -> None:
    """Leave Ray (stopping a local instance) if `init_ray` connected; a caller's own stays."""
    global _connected_here
    if _connected_here:
        import ray

        _connected_here = False
        ray.shutdown()


def ray_collector(
    cfg: DictConfig, factories: list, policy, *, frames: int, random_frames: int | None, check_room: bool = True
):
    """TorchRL's RayCollector: one actor per worker, each with its own env(s) and a copy of
    `policy`; batches are gathered synchronously (one slice of `frames_per_batch` per actor).
    Weights go to the actors through Ray's object store (`_object_store_weights`)."""
    from torchrl.collectors import Collector, MultiSyncCollector

    r, c = cfg.ray, cfg.collector
    remote = {"num_cpus": r.num_cpus_per_worker, "num_gpus": r.num_gpus_per_worker, "memory": None}
    options = {
        "remote_configs": remote,
        "num_workers_per_collector": r.envs_per_worker,
        "weight_sync_schemes": {"policy": _object_store_weights()},
        "collector_class": MultiSyncCollector if r.envs_per_worker > 1 else Collector,
        "collector_kwargs": {"auto_register_policy_transforms": False},
    }
    if r.envs_per_worker > 1:  # the actor's env processes share its factory: each gets its own seeds
        options["collector_kwargs"]["create_env_kwargs"] = [{"sub_env": i} for i in range(r.envs_per_worker)]
    if check_room:
        wait_for_room(cfg)
    problem = None
    try:
        collector = Collector(
            factories,
            policy,
            backend="ray",
            num_collectors=c.workers,
            sync=True,
            backend_options=options,
            frames_per_batch=c.frames_per_batch,
            total_frames=frames,
            init_random_frames=random_frames,
        )
    except worker_errors() as exc:  # RayCollector asks its actors about their envs as it starts them
        problem = start_error(exc)
        if problem is None:
            raise
    if problem is not None:
        # raised here, not in the `except`: the Ray error's traceback holds the half-built
        # RayCollector, whose __del__ stops its actors; it must go now, while Ray is joined
        # (later, its `ray.kill` would start a Ray instance of its own)
        gc.collect()
        raise ConfigError(problem)
    try:
        # connects the scheme (RayCollector warns when it iterates before the first update)
        # and sends the learner's weights, those the actors were just built with
        collector.update_policy_weights_()
    except worker_errors() as exc:
        problem = start_error(exc)
        if problem is not None:  # an actor could not build its env or policy: the same in every one
            collector.shutdown()
            raise ConfigError(problem) from None
        # an actor is gone already: its first batch raises the same, and the supervisor replaces it
    except BaseException:
        collector.shutdown()
        raise
    return collector


def wait_for_room(cfg: DictConfig) -> None:
    """At the start of a run, check that the cluster's nodes, all together, have the CPUs and
    GPUs that the actors ask for; if not, wait up to `ray.start_timeout_s` for nodes to join
    (a local instance, without `ray.address`, cannot grow: no wait), then raise a ConfigError
    saying what is needed and what is there. Ray itself would queue an actor that fits
    nowhere, and the run would wait for ever without a word. Resources that other jobs hold
    are not counted against the cluster: those actors just wait their turn. An autoscaling
    cluster adds nodes only for actors that wait, so give it ray.start_timeout_s=null."""
    import time

    import ray

    r, c = cfg.ray, cfg.collector
    if r.start_timeout_s is None:
        return  # wait as Ray does, for as long as it takes
    buffer_cpus = cfg.buffer.num_cpus if cfg.buffer.backend == "ray" else 0.0
    need = {"CPU": c.workers * r.num_cpus_per_worker + buffer_cpus, "GPU": c.workers * r.num_gpus_per_worker}
    deadline = time.monotonic() + (r.start_timeout_s if r.address is not None else 0.0)
    said = False
    while True:
        have = ray.cluster_resources()
        short = {k: v for k, v in need.items() if v > have.get(k, 0.0) + 1e-9}
        if not short:
            return
        if time.monotonic() >= deadline:
            break
        if not said:
            print(
                f"waiting up to ray.start_timeout_s={r.start_timeout_s:g} s for nodes with "
                f"{', '.join(f'{need[k]:g} {k}s' for k in short)} in all",
                file=sys.stderr,
                flush=True,
            )
            said = True
        time.sleep(1.0)
    wanted = ", ".join(f"{need[k]:g} {k}s" for k in short)
    raise ConfigError(
        f"the Ray cluster has {', '.join(f'{have.get(k, 0.0):g} {k}s' for k in short)} in all, and the "
        f"collection actors need {wanted} (collector.workers={c.workers} x ray.num_cpus_per_worker="
        f"{r.num_cpus_per_worker:g} CPUs, ray.num_gpus_per_worker={r.num_gpus_per_worker:g} GPUs"
        + (f", plus buffer.num_cpus={buffer_cpus:g}" if buffer_cpus else "")
        + (
            f"); no node joined within ray.start_timeout_s={r.start_timeout_s:g} s. Lower collector.workers "
            "or the per-worker resources, add nodes (`ray start --address=HEAD_IP:PORT`), or set "
            "ray.start_timeout_s=null to wait for them"
            if r.address is not None
            else "), and this machine's Ray instance cannot grow. Lower collector.workers or the per-worker "
            "resources, or give the instance more with ray.num_cpus"
        )
    )


def _object_store_weights():
    """The weight sync scheme for RayCollector (its `weight_sync_schemes={"policy": ...}`):
    `ObjectStoreWeightSync`, which puts the weights in Ray's object store once per update and
    has each actor load them before its next batch (actor calls run in order). TorchRL's
    default for Ray, RayWeightSyncScheme, opens a torch.distributed (gloo) group between
    learner and actors instead: it took ~17 s to set up on 2 cores, needs open ports between
    machines besides Ray's, and a dead actor breaks the group (gloo "Connection closed by
    peer") rather than raising Ray's actor error. No scheme of TorchRL's goes through the
    object store, hence this one. A fresh scheme per collector: a scheme holds its actors."""
    return _weight_sync_classes()["ObjectStoreWeightSync"]()


@functools.cache
def _weight_sync_classes() -> dict[str, type]:
    """`ObjectStoreWeightSync` and its transport, built on first use (TorchRL is imported only
    when Ray training starts) and then module attributes (`__getattr__` below), so that the
    copy of the scheme sent to each actor is pickled by reference to this module."""
    from tensordict import TensorDictBase
    from torchrl.weight_update import WeightSyncScheme

    class ObjectStoreTransport:
        """The learner's end for one collection actor (a TorchRL `TransportBackend`): hands it
        the weights' object-store reference in a call to its collector's public
        `update_policy_weights_`; Ray resolves the reference, and the actor's collector loads
        the weights into its policy (a single Collector) or passes them on to its env
        processes (a MultiSyncCollector), the same call TorchRL's receiving schemes end in."""

        def __init__(self, actor, model_id: str):
            self.actor, self.model_id = actor, model_id
            self._pending = None

        def send_weights_async(self, weights) -> None:
            self._pending = self.actor.update_policy_weights_.remote(weights, model_id=self.model_id)

        def wait_ack(self) -> None:
            """Wait for the actor to have loaded them: the actors are idle between synchronous
            batches, so this costs a round trip, and an actor that died (or could not load the
            weights) raises Ray's error here, in the learner, not on the next batch."""
            import ray

            pending, self._pending = self._pending, None
            if pending is not None:
                ray.get(pending)

        def send_weights(self, weights) -> None:
            self.send_weights_async(weights)
            self.wait_ack()

        def receive_weights(self, timeout=None, *, weights=None, model=None, strategy=None):
            return None  # nothing to fetch on the actor: the weights come with the call

        def setup_connection_and_weights_on_sender(self) -> None:
            pass  # no connection to open; the actors were built with the learner's weights

        def setup_connection_and_weights_on_receiver(self, *, worker_idx, weights=None, model=None, strategy=None):
            return None

    class ObjectStoreWeightSync(WeightSyncScheme):
        """A TorchRL `WeightSyncScheme` for RayCollector that sends the weights through Ray's
        object store: `ray.put` once per update (the detached tensors, on the learner's
        device), then one `update_policy_weights_` call per actor with the reference. No
        process group, no ports of its own; a dead actor raises Ray's actor error."""

        def create_transport(self, *, actor=None, **kwargs) -> ObjectStoreTransport:
            return ObjectStoreTransport(actor, self.model_id or "policy")

        def _init_on_sender_impl(
            self, model_id: str, context=None, *, remote_collectors=None, model=None, **kwargs
        ) -> None:
            if remote_collectors is None:
                remote_collectors = getattr(context, "remote_collectors", None)
            if remote_collectors is None:
                raise ValueError(f"{type(self).__name__} needs the collector's remote_collectors (its Ray actors)")
            self.model_id = model_id
            if context is not None:
                self.context = context
            if model is not None:
                self.model = model
            for worker_idx, actor in enumerate(remote_collectors):
                self._register_worker_sender(worker_idx=worker_idx, transport=self.create_transport(actor=actor))

        def _init_on_receiver_impl(self, model_id: str, context=None, **kwargs) -> None:
            # the actor's collector applies the weights itself (ObjectStoreTransport): the
            # receiving copy only records where it is
            self.model_id = model_id
            self.context = context
            self.worker_idx = kwargs.get("worker_idx")

        def prepare_weights(self, weights, model_id: str, strategy, context=None):
            import ray

            if isinstance(weights, ray.ObjectRef):
                return weights
            weights = super().prepare_weights(weights, model_id, strategy, context)
            if weights is None:
                raise RuntimeError(f"{type(self).__name__}: no weights to send for model {model_id!r}")
            if isinstance(weights, TensorDictBase):
                weights = weights.data  # plain tensors, not the learner's Parameters
            return ray.put(weights)

        def __getstate__(self):
            state = super().__getstate__()
            state["_sender_transports"] = None  # the actors' handles stay with the learner
            return state

    for cls in (ObjectStoreTransport, ObjectStoreWeightSync):
        cls.__module__, cls.__qualname__ = __name__, cls.__name__
    return {"ObjectStoreTransport": ObjectStoreTransport, "ObjectStoreWeightSync": ObjectStoreWeightSync}


def __getattr__(name: str):
    if name in ("ObjectStoreTransport", "ObjectStoreWeightSync"):
        return _weight_sync_classes()[name]
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def worker_errors() -> tuple[type[BaseException], ...]:
    """The Ray errors that mean an actor (its process) is gone, not that its code raised."""
    from ray.exceptions import ActorUnavailableError, RayActorError, WorkerCrashedError

    return RayActorError, ActorUnavailableError, WorkerCrashedError


class WorkerEnvError(RuntimeError):
    """A collection actor could not build its env (raised in the actor, by `building_worker`)."""


def building_worker(factory, seed: int, sub_env: int = 0):
    """In a collection actor: `seeding_worker`, with an error building the env marked as such.
    A failing actor constructor does not reach the learner as Ray's "creation task" error
    (Ray's error handling meets the half-built TorchRL collector and the worker process exits
    as if it had crashed); the mark, in the traceback Ray passes on, tells the two apart."""
    from .local import seeding_worker

    try:
        return seeding_worker(factory, seed, sub_env)
    except Exception as exc:
        raise WorkerEnvError(f"{type(exc).__name__}: {exc}") from exc


def start_error(exc: BaseException) -> str | None:
    """What went wrong, where `exc` (a Ray actor error) says a collection actor could not build
    its env (an unknown zoo agent, a scenario file missing on that node, bad settings): a
    configuration error, which a new actor would only repeat. None for an actor that died
    (its process killed, its node lost)."""
    from ray.exceptions import RayActorError

    if not isinstance(exc, RayActorError):
        return None
    mark = f"{WorkerEnvError.__name__}: "
    text = str(exc)
    lines = [x.split(mark, 1)[1].strip() for x in text.splitlines() if mark in x]
    if not lines:
        return None
    return (
        f"a collection worker (Ray actor) could not build its env: {lines[0]}. Frozen zoo agents and "
        "scenario files must be on every node, at the path this process uses (docs/cluster.md). "
        "The actor's error:\n" + text
    )


def replay_buffer(size: int, batch_size: int, num_cpus: float):
    """A TensorDictReplayBuffer held by a Ray actor; extend/sample/state_dict go through Ray."""
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
    from torchrl.data.replay_buffers.ray_buffer import RayReplayBuffer

    class RemoteReplayBuffer(RayReplayBuffer):
        """RayReplayBuffer with `load_state_dict` sent to the actor (for resumed runs)."""

        def load_state_dict(self, state_dict) -> None:
            import ray

            ray.get(self._rb.load_state_dict.remote(state_dict))

    return RemoteReplayBuffer(
        storage=functools.partial(LazyTensorStorage, size),
        batch_size=batch_size,
        replay_buffer_cls=TensorDictReplayBuffer,
        remote_config={"num_cpus": num_cpus, "num_gpus": 0},
    )

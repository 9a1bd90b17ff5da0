"""Plumbing shared by the training scripts: run folder and loggers, env factories and
collectors, episode metrics, checkpoints, evaluation. The algorithms live in dqn.py,
ppo.py and sac.py and read top to bottom; everything here is a plain function.
"""
from __future__ import annotations

import functools
import json
import os
import platform
import secrets
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from importlib import metadata
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase

from ..envs.core import EVENTS
from ..envs.torchrl_env import GROUP, make_torchrl_env
from ..models import ModelConfig
from .config import ConfigError, to_dict

PACKAGES = ("marl_drive", "torch", "torchrl", "tensordict", "numpy", "gymnasium", "pettingzoo", "libsumo",
            "eclipse-sumo", "hydra-core", "omegaconf", "wandb", "numba")
MASK = (GROUP, "mask")


# -- run folder, provenance, loggers --------------------------------------------------
@dataclass
class Counters:
    frames: int = 0  # env steps collected (each holds n_agents agent-steps)
    iterations: int = 0
    updates: int = 0  # optimiser steps
    episodes: int = 0
    worker_restarts: int = 0  # dead collection workers replaced (their batch dropped)


PROGRESS_EVERY_S = 2.0  # progress lines (logger.progress_bar=false): at most one per this many seconds


class Run:
    """A run folder with its loggers (wandb offline, CSV) and progress on stderr, whatever
    the loggers: a tqdm bar (logger.progress_bar=true) or else a line per iteration (the
    first and the last always, the others at most one per PROGRESS_EVERY_S seconds)."""

    def __init__(self, cfg: DictConfig, directory: Path, loggers: list, total_frames: int, initial_frames: int):
        self.cfg, self.dir, self.loggers = cfg, directory, loggers
        self.t0, self.frames0 = time.perf_counter(), initial_frames
        self.total_frames = total_frames
        self.saved_iteration: int | None = None  # the iteration of the last checkpoint written
        self.last_line: float | None = None  # when the last progress line was printed
        self.bar = None
        if cfg.logger.progress_bar:
            from tqdm import tqdm

            self.bar = tqdm(total=total_frames, initial=initial_frames, unit="frames", dynamic_ncols=True,
                            desc=f"{cfg.algo.name} {cfg.scenario.name}")

    def log(self, metrics: dict, counters: Counters) -> None:
        fps = (counters.frames - self.frames0) / max(time.perf_counter() - self.t0, 1e-9)
        metrics = {**metrics, "fps": fps, "agent_fps": fps * self.cfg.env.n_agents,
                   "frames": counters.frames, "updates": counters.updates,
                   "worker_restarts": counters.worker_restarts,
                   "elapsed_s": time.perf_counter() - self.t0}
        for logger in self.loggers:
            for key, value in metrics.items():
                if value is not None and np.isfinite(value):
                    logger.log_scalar(key, float(value), step=counters.frames)
        ret = metrics.get("episode_return")
        if self.bar is not None:
            self.bar.n = counters.frames
            self.bar.set_postfix(fps=f"{fps:.0f}", ret="-" if ret is None else f"{ret:.2f}", refresh=False)
            self.bar.refresh()
        else:
            self.progress_line(counters, fps, ret)

    def progress_line(self, counters: Counters, fps: float, ret: float | None) -> None:
        now = time.perf_counter()
        last = counters.frames >= self.total_frames
        if self.last_line is not None and not last and now - self.last_line < PROGRESS_EVERY_S:
            return
        self.last_line = now
        print(f"{self.cfg.algo.name} {self.cfg.scenario.name}: {counters.frames}/{self.total_frames} frames "
              f"({100 * counters.frames / max(self.total_frames, 1):.0f}%), iteration {counters.iterations}, "
              f"{fps:.0f} fps, return {'-' if ret is None else f'{ret:.2f}'}, episodes {counters.episodes}, "
              f"updates {counters.updates}, {now - self.t0:.0f} s", file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
        for logger in self.loggers:
            if type(logger).__name__ == "WandbLogger":
                logger.experiment.finish()


def start_run(cfg: DictConfig, initial_frames: int = 0) -> Run:
    """Create the run folder; record the resolved config, git revision and package versions."""
    if cfg.run_dir:
        directory = Path(cfg.run_dir)
    else:
        directory = Path("runs") / f"{cfg.algo.name}-{Path(str(cfg.scenario.name)).stem}-{time.strftime('%Y%m%d-%H%M%S')}"
    directory.mkdir(parents=True, exist_ok=True)
    if cfg.resume:
        tidy_for_resume(directory, initial_frames)
    (directory / "config.yaml").write_text(OmegaConf.to_yaml(cfg, resolve=True))
    provenance = {"git": git_revision(), "packages": package_versions(), "python": sys.version.split()[0],
                  "platform": platform.platform(), "argv": sys.argv, "started": time.strftime("%Y-%m-%dT%H:%M:%S")}
    (directory / "provenance.json").write_text(json.dumps(provenance, indent=2))
    loggers = []
    config = {**to_dict(cfg), "provenance": provenance}
    if cfg.logger.csv:
        from torchrl.record.loggers.csv import CSVLogger

        loggers.append(CSVLogger(exp_name="csv", log_dir=str(directory)))
    if cfg.logger.wandb:
        os.environ.setdefault("WANDB_SILENT", "true")
        from torchrl.record.loggers.wandb import WandbLogger

        # resume="allow" (WandbLogger's default) with the saved id: a resumed run continues the same wandb run
        loggers.append(WandbLogger(exp_name=directory.name, offline=True, save_dir=str(directory),
                                   project=cfg.logger.project, config=config, id=wandb_run_id(cfg, directory)))
    return Run(cfg, directory, loggers, cfg.collector.total_frames, initial_frames)


WANDB_ID_FILE = "wandb_run_id"


def wandb_run_id(cfg: DictConfig, directory: Path) -> str:
    """The wandb run id of this run folder: the one saved by the run being resumed (in this
    folder, or in the resumed checkpoint's run folder), else a new one; saved in `directory`."""
    candidates = [directory / WANDB_ID_FILE]
    if cfg.resume:
        candidates.append(find_checkpoint(cfg.resume).parent.parent / WANDB_ID_FILE)
    found = [p.read_text().strip() for p in candidates if p.is_file() and p.read_text().strip()]
    run_id = found[0] if cfg.resume and found else secrets.token_hex(4)  # wandb ids: 8 of [0-9a-z]
    tmp = directory / (WANDB_ID_FILE + ".tmp")
    tmp.write_text(run_id)
    os.replace(tmp, directory / WANDB_ID_FILE)
    return run_id


def tidy_for_resume(directory: Path, frames: int) -> None:
    """Before a resumed run logs into `directory`: remove checkpoint files a killed run left
    half-written (*.tmp), and cut each CSV log back to the rows of the resumed checkpoint
    (step <= its frames). Rows logged after that checkpoint belong to iterations the
    resumed run does again; a line cut short by the kill is dropped too."""
    for tmp in (directory / "checkpoints").glob("*.tmp"):
        tmp.unlink(missing_ok=True)
    for csv in (directory / "csv" / "scalars").glob("*.csv"):
        kept = []
        for line in csv.read_text().splitlines():
            parts = line.split(",")
            try:
                step, _ = int(parts[0]), float(parts[1])
            except (ValueError, IndexError):
                continue
            if len(parts) == 2 and step <= frames:
                kept.append(line + "\n")
        tmp = csv.with_suffix(".csv.tmp")
        tmp.write_text("".join(kept))
        os.replace(tmp, csv)


def git_revision() -> dict:
    src = Path(__file__).resolve().parents[2]
    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], cwd=src, capture_output=True, text=True, timeout=10)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=src,
                               capture_output=True, text=True, timeout=10)
        if rev.returncode == 0:
            return {"revision": rev.stdout.strip(), "dirty": bool(dirty.stdout.strip())}
    except (OSError, subprocess.SubprocessError):
        pass
    return {"revision": None, "dirty": None}


def package_versions() -> dict:
    out = {}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


# -- environments and collectors ---------------------------------------------------------
def setup_torch(cfg: DictConfig) -> None:
    """Seed torch; few threads (small networks: more threads cost more than they give)."""
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.torch_threads)


def env_factory(cfg: DictConfig, worker: int = 0, seed_offset: int = 0, scenes: bool = True):
    """A picklable factory of the TorchRL env for worker `worker` (its own seed): batched
    over env.num_envs scenes when that is above 1 (`scenes=False`: one scene, for specs)."""
    overrides = {**OmegaConf.to_container(cfg.scenario.params), **OmegaConf.to_container(cfg.env.overrides)}
    if scenes and cfg.env.get("num_envs", 1) > 1:
        overrides["num_envs"] = int(cfg.env.num_envs)
    return functools.partial(make_torchrl_env, cfg.scenario.name, n_agents=cfg.env.n_agents,
                             action=cfg.env.action, observations=tuple(cfg.env.observations),
                             seed=int(cfg.seed) + 1000 * worker + seed_offset, device=cfg.device, **overrides)


def spec_env(cfg: DictConfig):
    """An env to read specs from; it never resets, so it starts no SUMO. Every setting is
    validated here, before any simulation starts."""
    try:
        if cfg.env.get("num_envs", 1) > 1:  # every setting checked with the scenes (their networks are built here)
            env_factory(cfg)().close()
        return env_factory(cfg, scenes=False)()
    except ValueError as exc:
        raise ConfigError(f"bad environment settings: {exc}") from None


def make_collector(cfg: DictConfig, policy, counters: Counters, init_random_frames: int = 0):
    """Collection for the frames still to do, supervised (`workers.SupervisedCollector`): in
    k worker processes (collector.workers=k), in k Ray actors (collector.backend=ray), or in
    this process (one worker, collector.isolate=false). Dead workers are replaced
    (counters.worker_restarts)."""
    from .workers import SupervisedCollector

    c = cfg.collector
    remaining = c.total_frames - counters.frames
    if remaining <= 0:
        raise ConfigError(f"the resumed run already has {counters.frames} frames, collector.total_frames="
                          f"{c.total_frames}: raise collector.total_frames to train further")
    uses_ray = "ray" in (c.backend, cfg.buffer.backend)
    if uses_ray:
        from .ray_backend import init_ray

        init_ray(cfg)

    def build(frames: int, random_frames: int | None, generation: int):
        # a resumed run, and each set of replacement workers, starts new episodes with seeds of its own
        offset = counters.iterations + 7919 * generation
        factories = [env_factory(cfg, w, seed_offset=offset) for w in range(c.workers)]
        if not collects_in_learner(cfg):  # the factories run in worker processes
            factories = [functools.partial(_seeding_worker, f, int(f.keywords["seed"])) for f in factories]
        frames = max(frames, c.frames_per_batch)
        if c.backend == "ray":
            from .ray_backend import ray_collector

            return ray_collector(cfg, factories, policy, frames=frames, random_frames=random_frames,
                                 check_room=generation == 0)  # replacements wait for Ray as Ray does
        return local_collector(cfg, factories, policy, frames=frames, random_frames=random_frames)

    def on_restart(reason: str) -> None:
        counters.worker_restarts += 1

    collector = SupervisedCollector(build, total_frames=remaining, random_frames=init_random_frames - counters.frames,
                                    max_restarts=c.max_worker_restarts, on_restart=on_restart, backend=c.backend)
    if uses_ray:
        from .ray_backend import disconnect

        shutdown = collector.shutdown

        def shutdown_and_disconnect() -> None:
            try:
                shutdown()
            finally:
                disconnect()

        collector.shutdown = shutdown_and_disconnect
    return collector


def _seeding_worker(factory, seed: int, sub_env: int = 0):
    """In a collection worker: seed its torch RNG (the policy's action sampling) with its
    env's seed, then build the env. A new process otherwise starts from a random seed, and
    the same config would not give the same run twice. `sub_env` tells apart the env
    processes of one Ray actor (ray.envs_per_worker), which share a factory."""
    seed += SUB_ENV_SEED_STRIDE * sub_env
    torch.manual_seed(seed)
    return factory(seed=seed)


SUB_ENV_SEED_STRIDE = 1_000_003  # a prime far above the worker (1000 x k) and restart (7919 x k) offsets


def collects_in_learner(cfg: DictConfig) -> bool:
    """Whether the learner's own process steps the env (one local worker, collector.isolate=false)."""
    c = cfg.collector
    return c.backend == "local" and c.workers == 1 and not c.isolate


def local_collector(cfg: DictConfig, factories: list, policy, *, frames: int, random_frames: int | None):
    """TorchRL Collector on this machine: a MultiSyncCollector whose worker processes share
    the learner's weights without acknowledgements (an acknowledgement from a dead worker
    would be waited for without end); in this process for one worker with
    collector.isolate=false."""
    from torchrl.collectors import Collector
    from torchrl.weight_update import SharedMemWeightSyncScheme

    common = dict(frames_per_batch=cfg.collector.frames_per_batch, total_frames=frames,
                  init_random_frames=random_frames, auto_register_policy_transforms=False)
    if collects_in_learner(cfg):
        return Collector(factories[0], policy, **common)
    scheme = SharedMemWeightSyncScheme(atomic=False, sync=False)
    return Collector(factories, policy, num_collectors=len(factories), sync=True,
                     backend_options={"weight_sync_schemes": {"policy": scheme}}, **common)


def replay_buffer(cfg: DictConfig, size: int, batch_size: int):
    """The off-policy replay buffer: with the learner (buffer.backend=local) or in a Ray actor."""
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

    if cfg.buffer.backend == "ray":
        from . import ray_backend

        ray_backend.init_ray(cfg)
        return ray_backend.replay_buffer(size, batch_size, cfg.buffer.num_cpus)
    return TensorDictReplayBuffer(storage=LazyTensorStorage(size), batch_size=batch_size)


def model_config(cfg: DictConfig, centralised_critic: bool = False) -> ModelConfig:
    m = cfg.model
    return ModelConfig(share_params=m.share_params, centralised_critic=centralised_critic, hidden=m.hidden,
                       depth=m.depth, cnn_channels=m.cnn_channels)


# -- metrics ------------------------------------------------------------------------------
def count_batch(counters: Counters, batch: TensorDictBase) -> None:
    """Count a collected batch: its frames (a step of one scene each), the iteration, and the
    episodes that ended in it (every True of the root ("next", "done"), whatever the batch's
    dims: (T,), (workers, T), (num_envs, T) ...)."""
    counters.frames += batch.numel()
    counters.iterations += 1
    counters.episodes += episodes_ended(batch)


def episodes_ended(batch: TensorDictBase) -> int:
    """Episodes that ended in a batch: one per True of the root ("next", "done")."""
    return int(batch.get(("next", "done")).sum())


def episode_metrics(batch: TensorDictBase) -> dict:
    """Training metrics of a collected batch: episodes that ended in it (return per ego,
    success / collision / off-road rates per ego) and the reward per live agent-step."""
    nxt = batch.get("next")
    live = batch.get(MASK)
    reward = nxt.get((GROUP, "reward")).squeeze(-1)
    out = {"reward_per_agent_step": float(reward[live].mean()) if live.any() else None}
    ended = nxt.get("done").squeeze(-1)  # (...,) the whole episode ended at this step
    if ended.any():
        out["episode_return"] = float(nxt.get((GROUP, "info", "episode_return"))[ended].mean())
        out["episodes"] = episodes_ended(batch)
    events = nxt.get((GROUP, "info", "events"))  # (..., n, E): True on the step it happened
    finished = nxt.get((GROUP, "done")).squeeze(-1) & live  # egos that finished at this step
    if finished.any():
        for name in ("reached_goal", "collision", "off_road"):
            out[f"rate_{name}"] = float(events[..., EVENTS.index(name)][finished].float().mean())
    social = nxt.get("social", None)  # vehicles zoo agents drive, apart from the egos
    if social is not None:
        out["social_driven_per_step"] = float(social.get("driven").mean())
        for name in ("collision", "off_road", "reached_goal", "lost"):
            out[f"social_{name}"] = int(social.get(name).sum())
    return out


# -- checkpoints ----------------------------------------------------------------------------
def save_checkpoint(run: Run, state: dict, counters: Counters) -> Path:
    """Write <run>/checkpoints/iter_<k>.pt atomically (tmp + rename), keep the last few."""
    folder = run.dir / "checkpoints"
    folder.mkdir(exist_ok=True)
    path = folder / f"iter_{counters.iterations:06d}.pt"
    payload = {**state, "counters": asdict(counters), "config": to_dict(run.cfg), "algo": run.cfg.algo.name,
               "torch_rng": torch.get_rng_state(), "format": 1}
    tmp = path.with_suffix(".pt.tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)
    latest = folder / "latest"
    latest_tmp = folder / "latest.tmp"
    latest_tmp.write_text(path.name)
    os.replace(latest_tmp, latest)
    for old in sorted(folder.glob("iter_*.pt"))[: -run.cfg.keep_checkpoints]:
        old.unlink()
    run.saved_iteration = counters.iterations
    return path


def batches(collector, run: Run, counters: Counters, state):
    """The collector's batches. If collecting fails from outside the learner (a SUMO error
    in the learner's own env, workers that keep dying, Ctrl-C), the iterations done since the
    last checkpoint are saved first: the failure comes between iterations, so `state()` is
    whole, and `resume=<run>` goes on from there. Other errors (NaN actions from diverged
    weights, for instance) save nothing: the last periodic checkpoint stays `latest`."""
    from ..envs import SimulationError
    from .workers import WorkerFault

    if run.saved_iteration is None:
        run.saved_iteration = counters.iterations  # fresh: nothing to save; resumed: its checkpoint
    iterator = iter(collector)
    while True:
        try:
            batch = next(iterator)
        except StopIteration:
            return
        except (KeyboardInterrupt, WorkerFault, SimulationError) as exc:
            if run.saved_iteration != counters.iterations:
                try:
                    path = save_checkpoint(run, state(), counters)
                    print(f"collection failed ({type(exc).__name__}); iterations up to {counters.iterations} "
                          f"are saved in {path}; go on with resume={run.dir}", file=sys.stderr, flush=True)
                except Exception as save_error:  # the collection error is the one to see
                    print(f"collection failed ({type(exc).__name__}) and saving the iterations since the last "
                          f"checkpoint failed too: {save_error!r}", file=sys.stderr, flush=True)
            raise
        yield batch


def find_checkpoint(path) -> Path:
    """A checkpoint file, or a run folder / its checkpoints folder (-> the latest)."""
    p = Path(path)
    if p.is_dir():
        folder = p / "checkpoints" if (p / "checkpoints").is_dir() else p
        latest = folder / "latest"
        if latest.is_file() and (folder / latest.read_text().strip()).is_file():
            return folder / latest.read_text().strip()
        found = sorted(folder.glob("iter_*.pt"))
        if found:
            return found[-1]
        raise FileNotFoundError(f"no checkpoint in {p} (expected checkpoints/iter_*.pt)")
    if not p.is_file():
        raise FileNotFoundError(f"checkpoint {str(path)!r} does not exist; give a .pt file or a run folder")
    return p


def load_checkpoint(path) -> dict:
    p = find_checkpoint(path)
    state = torch.load(p, map_location="cpu", weights_only=False)
    if not isinstance(state, dict) or state.get("format") != 1:
        raise ValueError(f"{p} is not a marl_drive checkpoint")
    state["path"] = str(p)
    return state


def check_resume_matches(cfg: DictConfig, state: dict) -> None:
    """A resumed run must build the same networks: same algorithm, agents, spaces, model."""
    saved = state["config"]
    current = to_dict(cfg)
    keys = [("algo", "name"), ("env", "n_agents"), ("env", "action"), ("env", "observations"),
            ("model", None), ("scenario", "name")]
    for section, key in keys:
        a = saved[section] if key is None else saved[section][key]
        b = current[section] if key is None else current[section][key]
        if a != b:
            where = section if key is None else f"{section}.{key}"
            raise ConfigError(f"resume={state['path']}: the checkpoint has {where}={a!r}, this run {b!r}")


def restore(state: dict, counters: Counters, lr: float | None = None, **modules) -> None:
    """Load state dicts saved under the same names (loss, optim, buffer ...) and counters;
    `lr` (this run's learning rate) replaces the optimiser's saved one."""
    for name, module in modules.items():
        if module is not None:
            if isinstance(module, torch.nn.Module):
                load_module_state(module, state[name])
            else:
                module.load_state_dict(state[name])
    if lr is not None and "optim" in modules:
        for group in modules["optim"].param_groups:
            group["lr"] = lr
    for k, v in state["counters"].items():
        setattr(counters, k, v)
    torch.set_rng_state(state["torch_rng"])


def load_module_state(module: torch.nn.Module, saved: dict) -> None:
    """`load_state_dict`, also for buffers a module registers on first use (SACLoss's
    `_target_entropy`): a fresh module lacks them, so they are registered from the saved state."""
    missing, unexpected = module.load_state_dict(saved, strict=False)
    if missing:
        raise RuntimeError(f"the checkpoint lacks {missing} of {type(module).__name__}")
    for key in unexpected:
        owner, _, name = key.rpartition(".")
        target = module.get_submodule(owner)
        known = name in target._parameters or name in target._buffers or name in target._modules
        if known or not isinstance(saved[key], torch.Tensor):
            raise RuntimeError(f"the checkpoint has {key!r}, which {type(module).__name__} does not")
        if hasattr(target, name):  # the plain setting the buffer is computed from ("auto")
            delattr(target, name)
        target.register_buffer(name, saved[key].clone())


def start_or_resume(cfg: DictConfig, lr: float, **modules) -> Counters:
    """Fresh counters, or with `resume=PATH` the checkpoint's counters and the state of
    `modules` (loss, optim, buffer ...), after checking it builds the same networks."""
    counters = Counters()
    if cfg.resume:
        state = load_checkpoint(cfg.resume)
        check_resume_matches(cfg, state)
        restore(state, counters, lr=lr, **modules)
        print(f"resumed from {state['path']}: iteration {counters.iterations}, {counters.frames} frames",
              file=sys.stderr, flush=True)
    return counters


def end_iteration(run: Run, cfg: DictConfig, counters: Counters, state) -> bool:
    """Checkpoint every `checkpoint_every` iterations and at the end (`state()` gives what to
    save); True once the frame budget is spent."""
    done = counters.frames >= cfg.collector.total_frames
    if counters.iterations % cfg.checkpoint_every == 0 or done:
        save_checkpoint(run, state(), counters)
    return done


# -- evaluation ---------------------------------------------------------------------------
def eval_policy(state: dict, env):
    """The deterministic policy of a checkpoint, rebuilt from its config and weights."""
    from ..models import greedy_q_policy, q_network, stochastic_actor

    cfg = OmegaConf.create(state["config"])
    algo = state["algo"]
    model = model_config(cfg, centralised_critic=bool(cfg.algo.get("centralised_critic", False)))
    if algo == "dqn":
        qnet = q_network(env, model)
        qnet.load_state_dict(state["networks"]["qnet"])
        return greedy_q_policy(env, qnet)
    actor = stochastic_actor(env, model)
    actor.load_state_dict(state["networks"]["actor"])
    return actor


def baseline_policy(name: str, env, seed: int | None = None):
    """A TensorDict policy for the TorchRL `env` from a baseline name (random, keep_lane,
    sumo) or any zoo agent: one batched `act` over every slot per step. A `sumo_driven`
    agent hands the egos to SUMO's own models (its actions are ignored)."""
    from .. import zoo
    from ..policies import ZOO_NAMES

    try:
        agent = zoo.make(ZOO_NAMES.get(name, name), env=env)
    except ValueError as exc:
        raise ValueError(f"policy {name!r}: {exc}") from None
    agent.reset(seed)
    env.core.set_sumo_driven(np.full(env.core.n, bool(agent.sumo_driven)))
    dtype = env.action_spec[(GROUP, "action")].dtype

    def policy(td: TensorDictBase) -> TensorDictBase:
        obs = td.get((GROUP, "observation")).to_dict()
        obs = {k: ({kk: vv.numpy() for kk, vv in v.items()} if isinstance(v, dict) else v.numpy())
               for k, v in obs.items()}
        td.set((GROUP, "action"), torch.as_tensor(np.asarray(agent.act(obs)), dtype=dtype))
        return td

    return policy


def run_episodes(env, policy, episodes: int, *, seed: int, video_path: Path | None = None,
                 video_every: int = 2, video_size: int = 400) -> tuple[list[dict], str | None]:
    """Drive `episodes` episodes deterministically (episode k with seed `seed + k`); per
    episode and ego: return, outcome flags, mean speed while live, final route progress and
    route completion (progress / route length to the goal, goal missions only). Optionally
    a GIF of the first. Success is reaching the goal; on an endless mission (the loop) it is
    reaching the time limit with no collision, no leaving the road and not being lost."""
    from tensordict.nn import set_interaction_type
    from torchrl.envs.utils import ExplorationType, step_mdp

    results, frames, video_note = [], [], None
    can_render = video_path is not None and callable(getattr(env.core, "render", None))
    if video_path is not None and not can_render:
        video_note = "no video: this environment cannot render"
    ev = {name: EVENTS.index(name) for name in ("reached_goal", "collision", "off_road", "lost", "reached_max_steps")}
    goal, has_goal = env.core.goal_progress.tolist(), env.core.has_goal.tolist()
    with torch.no_grad(), set_interaction_type(ExplorationType.DETERMINISTIC):
        for episode in range(episodes):
            env.set_seed(seed + episode)
            td = env.reset()
            n = env.n_agents
            flags = torch.zeros(n, len(ev), dtype=torch.bool)
            speed_sum, live_steps, steps = torch.zeros(n), torch.zeros(n), 0
            while True:
                if episode == 0 and can_render and steps % video_every == 0:
                    try:
                        frames.append(env.core.render(max_size=video_size))
                    except Exception as exc:  # a render failure must not lose the evaluation
                        can_render, video_note = False, f"no video: rendering failed ({exc})"
                live = td.get(MASK).clone()
                td = env.step(policy(td))
                nxt = td.get("next")
                info = nxt.get((GROUP, "info"))
                flags |= info.get("events")[:, list(ev.values())]
                speed_sum += info.get("speed") * live
                live_steps += live
                steps += 1
                if bool(nxt.get("done").all()):
                    break
                td = step_mdp(td)
            social = env.core.social_stats() if callable(getattr(env.core, "social_stats", None)) else {}
            results.append({"episode": episode, "steps": steps, **_social_counts(social), "agents": [
                {"agent": f"ego_{i}", "return": float(info.get("episode_return")[i]),
                 "success": bool(flags[i, 0]) if has_goal[i] else bool(flags[i, 4]) and not bool(flags[i, 1:4].any()),
                 "collision": bool(flags[i, 1]), "off_road": bool(flags[i, 2]),
                 "mean_speed": float(speed_sum[i] / max(float(live_steps[i]), 1.0)),
                 "route_progress": float(info.get("route_progress")[i]),
                 "route_completion": (min(1.0, float(info.get("route_progress")[i]) / goal[i])
                                      if has_goal[i] else None)} for i in range(n)]})
    if frames:
        import imageio.v2 as imageio

        imageio.mimsave(video_path, frames, duration=0.1 * video_every, loop=0)
        video_note = f"video of episode 0: {video_path}"
    return results, video_note


SOCIAL_COUNTS = ("captured", "released", "driven_steps", "max_driven", "collision", "off_road", "reached_goal", "lost")


def _social_counts(stats: dict) -> dict:
    """An episode's social-vehicle counts (bubbles, social agents), kept apart from the egos'."""
    return {"social": {k: int(stats[k]) for k in SOCIAL_COUNTS if k in stats}} if stats else {}


METRICS = ("success", "collision", "off_road", "mean_speed", "route_progress", "route_completion", "return")
CI_METHOD = "percentile bootstrap over episodes (episode = mean over its egos), 95 %, 2000 resamples"


def summarise(results: list[dict], resamples: int = 2000) -> dict:
    """Per ego and overall: success, collision and off-road rates, mean speed, route
    progress and completion, return; overall also with a 95 % confidence interval: a
    percentile bootstrap over episodes (pooled over seeds), each episode's value the mean
    over its egos (egos of one episode are not independent, episodes are)."""
    n = len(results[0]["agents"])
    per_agent = {}
    for i in range(n):
        rows = [r["agents"][i] for r in results]
        per_agent[f"ego_{i}"] = {k: _mean([row.get(k) for row in rows]) for k in METRICS}
    overall, ci = {}, {}
    rng = np.random.default_rng(0)
    picks = rng.integers(len(results), size=(resamples, len(results)))
    for k in METRICS:
        per_episode = np.array([_mean([a.get(k) for a in r["agents"]]) for r in results], float)
        ok = np.isfinite(per_episode)
        overall[k] = float(per_episode[ok].mean()) if ok.any() else None
        if ok.all():
            means = per_episode[picks].mean(axis=1)
            ci[k] = [float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))]
        else:
            ci[k] = None
    wilson = {}  # rates over every ego-episode: never degenerate at 0 or 1, but treats egos as independent
    for k in ("success", "collision", "off_road"):
        flags = [bool(a[k]) for r in results for a in r["agents"]]
        wilson[k] = wilson_interval(sum(flags), len(flags))
    out = {"episodes": len(results), "per_agent": per_agent, "overall": overall, "ci95": ci,
           "ci_method": CI_METHOD, "wilson95": wilson}
    social = [r["social"] for r in results if "social" in r]
    if social:  # totals over the episodes; max_driven is the most at once in any episode
        out["social"] = {k: (max if k == "max_driven" else sum)(s.get(k, 0) for s in social) for k in SOCIAL_COUNTS}
    return out


def wilson_interval(successes: int, trials: int, z: float = 1.96) -> list[float]:
    """The Wilson score interval of a binomial rate (95 % by default)."""
    p, n = successes / trials, trials
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return [float(max(0.0, centre - half)), float(min(1.0, centre + half))]


def _mean(values) -> float | None:
    values = [float(v) for v in values if v is not None]
    return float(np.mean(values)) if values else None  # None: no value (JSON null)

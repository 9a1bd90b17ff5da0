"""marl_drive's PPO against Stable-Baselines3 PPO on the same env, two ways: on
`marl_drive.interop.sb3_vec_env` (SB3's VecEnv on the core's arrays, the scenes included) and
through SuperSuit's parameter-sharing vectorisation of the PettingZoo env (what a PettingZoo
user would otherwise pick). All three train in this run, on this machine, with the same
budget, network and hyper-parameters, and all are evaluated by the same code
(`marl_drive.train.common.run_episodes` / `summarise`, the evaluation of `marl-drive eval`).

  python benchmarks/sb3_compare.py [--scenario merge] [--agents 4] [--frames 20000] [--seed 0]
      [--episodes 10] [--eval-seeds S ...] [--frames-per-batch N] [--minibatch N] [--num-envs K]
      [--env KEY=VALUE ...] [--out FILE]

Needs Stable-Baselines3 and SuperSuit (`pip install -e ".[compare]"`), best in a venv of their own:
  python -m venv /tmp/sb3venv && /tmp/sb3venv/bin/pip install torch==2.13.0
  /tmp/sb3venv/bin/pip install -e . "stable-baselines3==2.9.2" "supersuit==3.11.0"

The setups
- marl_drive: `marl_drive.train.ppo` (what `marl-drive train algo=ppo` runs) on the TorchRL
  view, shared parameters, one collector worker, CSV logging only, collecting in the
  learner's process (`collector.isolate=false`: one process, like SB3's).
- marl_drive_prefetch: the same with the collector in a worker process that collects the
  next batch while the learner updates, each batch whole from the weights of the iteration
  before (`collector.isolate=true collector.prefetch=true`: repeatable for a seed).
- marl_drive_async: the same with TorchRL's asynchronous collector (`collector.sync=false`),
  whose worker takes new weights whenever they come. Both worker setups are two processes,
  and their CPU seconds count the worker's.
- sb3: `marl_drive.interop.sb3_vec_env(...)` with the config's scenes (`--num-envs`) and
  respawn setting: one VecEnv index per ego slot, flattened observations (the same
  `gymnasium.spaces.flatten` layout), per-index episode ends with `terminal_observation` and
  `TimeLimit.truncated`; `PPO(seed=...)` seeds it. An ego's episode starts with one not-live
  step (SUMO inserts it during the next step); without respawn a finished ego's index waits
  in that state until its scene restarts. SB3 learns from those steps (no masks); marl_drive
  masks them.
- sb3_supersuit: `marl_drive.make_env(scenario, n_agents=N, action="lane")` (the PettingZoo ParallelEnv,
  default vector observations) -> `FlatObs` (this file: the Dict observation flattened with
  `gymnasium.spaces.flatten` into one Box of 292 values, and picklable, which SuperSuit's
  vectorisation needs) -> black death (finished egos keep their slot with a zero observation
  and zero reward until the episode ends: SuperSuit's vectorisation needs a fixed agent set)
  -> `supersuit.pettingzoo_env_to_vec_env_v1` (one vec-env slot per ego: parameter sharing)
  -> `supersuit.concat_vec_envs_v1(..., 1, num_cpus=0, base_class="stable_baselines3")` ->
  `stable_baselines3.PPO("MlpPolicy", ...)`. The black-death wrapper is SuperSuit's
  `black_death_v3` with one line fixed: SuperSuit 3.11.0 ends the episode only when every
  ego is terminated AND truncated at once, which a marl_drive ego never is, so the wrapped
  env is stepped past its end and raises (fixed upstream in SuperSuit PR #265, not released).

What a frame is: marl_drive counts env steps (a step of one scene: n_agents agent-steps); SB3 counts
vec-env steps of one slot, i.e. agent-steps. `--frames` is the budget in env steps: marl_drive
gets `collector.total_frames=frames`, SB3 `total_timesteps=frames * agents`, so both see the
same agent-steps (finished egos' slots count in both: masked in marl_drive, black death in
SB3). Both round up to whole batches; the table reports what each actually collected.

Matched: the MLP (marl_drive's actor and critic are separate `model.depth` x `model.hidden`
tanh MLPs over symlog inputs: SB3 gets `net_arch=dict(pi=[h]*d, vf=[h]*d)`, tanh, a symlog
features extractor, PyTorch's default init instead of orthogonal), gamma, GAE lambda, clip,
learning rate, Adam eps (1e-8), epochs, rollout size (`collector.frames_per_batch` env steps =
`n_steps` per slot), minibatch (`algo.minibatch_size` env steps = `batch_size` of
minibatch_size * agents agent-steps), entropy coefficient, gradient-norm clip, advantage
normalisation, torch threads. See the README in this folder for what still differs.

Frames/s: training only, wall clock (SUMO start-up and the worker process' start included; the
training modules, torchrl and SB3, imported before the clock starts for both), steady (from the end of the
first training iteration, collection + update, to the end of the last, as
benchmarks/train_throughput.py) and per CPU second of the training process (its user + system
time: on a machine shared with other jobs the two setups, trained one after the other, may
see different loads; CPU time is the fairer cost). Each setup trains and evaluates in a subprocess of its own
(libsumo holds one simulation per process). Writes benchmarks/results/sb3_compare.json.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from importlib import metadata
from pathlib import Path

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

HERE = Path(__file__).resolve().parent
DEFAULT_OUT = HERE / "results" / "sb3_compare.json"
INSTALL = (
    'pip install "stable-baselines3==2.9.2" "supersuit==3.11.0"  (best in a venv of its own; '
    "see the header of benchmarks/sb3_compare.py)"
)
VERSIONS = (
    "marl_drive",
    "torch",
    "torchrl",
    "tensordict",
    "stable_baselines3",
    "supersuit",
    "pettingzoo",
    "gymnasium",
    "numpy",
    "libsumo",
)
SETUPS = ("marl_drive", "marl_drive_prefetch", "marl_drive_async", "sb3", "sb3_supersuit")
# marl_drive_prefetch and marl_drive_async: the same PPO with its collector in a worker process that collects
# the next batch while the learner updates (collector.prefetch=true / collector.sync=false): two processes,
# which the CPU time counts


def require_sb3():
    """Import stable_baselines3 and supersuit, or exit with the pip command that installs them."""
    try:
        import stable_baselines3
        import supersuit
    except ImportError as exc:
        raise SystemExit(
            f"sb3_compare needs Stable-Baselines3 and SuperSuit ({exc}); install them with\n  {INSTALL}"
        ) from None
    return stable_baselines3, supersuit


# -- the shared configuration -------------------------------------------------------------
def make_config(args, run_dir: str | None = None, extra: tuple[str, ...] = ()):
    """marl_drive's training config for this comparison; SB3 reads its settings from it too."""
    from marl_drive.train import compose

    scenario = (
        [f"scenario={args.scenario}"]
        if _is_config(args.scenario)
        else ["scenario=custom", f"scenario.name={args.scenario}"]
    )  # a .net.xml / .sumocfg path
    over = [
        "algo=ppo",
        *scenario,
        f"env.n_agents={args.agents}",
        "env.action=lane",
        "model.share_params=true",
        f"collector.total_frames={args.frames}",
        "collector.workers=1",
        f"seed={args.seed}",
        "logger=csv",
        "collector.isolate=false",  # one process, like SB3's, so that CPU time covers collection
        "checkpoint_every=1000000",
    ]
    if args.frames_per_batch:
        over.append(f"collector.frames_per_batch={args.frames_per_batch}")
    if args.num_envs > 1:  # marl_drive and sb3_vec_env; libsumo runs one simulation per process, so
        over.append(f"env.num_envs={args.num_envs}")  # SuperSuit's vectorisation in one process holds one env
    if args.minibatch:
        over.append(f"algo.minibatch_size={args.minibatch}")
    over += [f"env.overrides.{kv}" for kv in args.env or ()]
    if run_dir:
        over.append(f"run_dir={run_dir}")
    return compose([*over, *extra])


def _is_config(scenario: str) -> bool:
    from marl_drive.train.config import preset_file

    return preset_file("scenario", scenario) is not None


def env_kwargs(cfg) -> dict:
    """make_env arguments of the config (scenario parameters and env settings included)."""
    from omegaconf import OmegaConf

    return dict(
        scenario=str(cfg.scenario.name),
        n_agents=int(cfg.env.n_agents),
        action=str(cfg.env.action),
        observations=tuple(cfg.env.observations),
        seed=int(cfg.seed),
        **OmegaConf.to_container(cfg.scenario.params),
        **OmegaConf.to_container(cfg.env.overrides),
    )


def sb3_hyperparameters(cfg, scenes: int = 1) -> dict:
    """SB3 PPO arguments equal to marl_drive's PPOConfig / model config (see the header); with
    `scenes` in the SB3 vec env, each rollout holds frames_per_batch / scenes steps of every index."""
    import torch

    a, n, m = cfg.algo, int(cfg.env.n_agents), cfg.model
    return dict(
        n_steps=int(cfg.collector.frames_per_batch) // scenes,
        batch_size=int(a.minibatch_size) * n,
        n_epochs=int(a.epochs),
        learning_rate=float(a.lr),
        gamma=float(a.gamma),
        gae_lambda=float(a.lmbda),
        clip_range=float(a.clip_epsilon),
        ent_coef=float(a.entropy_coeff),
        # marl_drive: smooth-L1 value loss x critic_coeff, = 0.5 * MSE for errors below 1
        vf_coef=0.5 * float(a.critic_coeff),
        max_grad_norm=float(a.max_grad_norm),
        normalize_advantage=bool(a.normalize_advantage),
        policy_kwargs=dict(
            net_arch=dict(pi=[int(m.hidden)] * int(m.depth), vf=[int(m.hidden)] * int(m.depth)),
            activation_fn=torch.nn.Tanh,
            ortho_init=False,
            features_extractor_class=symlog_extractor(),
            optimizer_kwargs=dict(eps=1e-8),
        ),
    )


# -- SB3 + SuperSuit ----------------------------------------------------------------------
def _flat_env_class():
    from pettingzoo import ParallelEnv

    class FlatObs(ParallelEnv):
        """marl_drive's ParallelEnv with each agent's Dict observation flattened by
        `gymnasium.spaces.flatten` (one float32 Box). Pickles as its make_env arguments:
        SuperSuit's vectorisation copies the env by pickling it, and a marl_drive env holds
        a sumolib network that does not pickle."""

        def __init__(self, kwargs: dict):
            import gymnasium

            import marl_drive

            self._kwargs = dict(kwargs)
            self.env = marl_drive.make_env(**kwargs)
            self.possible_agents = list(self.env.possible_agents)
            self.metadata = self.env.metadata
            self.render_mode = None
            self.dict_space = self.env.observation_space(self.possible_agents[0])
            self._space = gymnasium.spaces.flatten_space(self.dict_space)
            self._flatten = gymnasium.spaces.flatten

        def __reduce__(self):
            return (make_flat_env, (self._kwargs,))

        @property
        def agents(self):
            return self.env.agents

        def observation_space(self, agent):
            return self._space

        def action_space(self, agent):
            return self.env.action_space(agent)

        def _flat(self, obs: dict) -> dict:
            return {a: self._flatten(self.dict_space, o) for a, o in obs.items()}

        def reset(self, seed=None, options=None):
            obs, infos = self.env.reset(seed=seed, options=options)
            return self._flat(obs), infos

        def step(self, actions):
            obs, rewards, terms, truncs, infos = self.env.step(actions)
            return self._flat(obs), rewards, terms, truncs, infos

        def close(self):
            self.env.close()

    return FlatObs


def make_flat_env(kwargs: dict):
    return _flat_env_class()(kwargs)


def black_death(env):
    """SuperSuit's `black_death_v3` with its episode end fixed (terminated OR truncated)."""
    import numpy as np
    from supersuit.multiagent_wrappers.black_death import black_death_par

    class BlackDeath(black_death_par):
        def step(self, actions):
            obss, rews, terms, truncs, infos = self.env.step({a: actions[a] for a in self.env.agents})
            dead = [a for a in self.agents if a not in obss]
            zeros = {a: np.zeros_like(self.observation_space(a).low) for a in dead}
            done = bool((np.fromiter(terms.values(), bool) | np.fromiter(truncs.values(), bool)).all())
            dones = {a: done for a in self.agents}
            agents = list(self.agents)
            if done:
                self.agents.clear()
            return (
                {**zeros, **obss},
                {**{a: 0.0 for a in dead}, **rews},
                dones,
                dict(dones),
                {**{a: {} for a in agents if a not in obss}, **infos},
            )

    return BlackDeath(env)


def symlog_extractor():
    """SB3 features extractor: symlog of the flat observation (marl_drive's encoder input)."""
    import torch
    from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

    class Symlog(BaseFeaturesExtractor):
        def __init__(self, observation_space):
            super().__init__(observation_space, features_dim=int(observation_space.shape[0]))

        def forward(self, obs):
            return torch.sign(obs) * torch.log1p(torch.abs(obs))

    return Symlog


def make_sb3_vec_env(cfg):
    """The SuperSuit route: (vec env, the unused original PettingZoo env)."""
    _, ss = require_sb3()
    env = black_death(make_flat_env(env_kwargs(cfg)))
    vec = ss.pettingzoo_env_to_vec_env_v1(env)
    return ss.concat_vec_envs_v1(vec, 1, num_cpus=0, base_class="stable_baselines3"), env


def make_native_vec_env(cfg):
    """`marl_drive.interop.sb3_vec_env` with the config's scenes and respawn setting."""
    from marl_drive.interop import sb3_vec_env

    kwargs = env_kwargs(cfg)
    kwargs.setdefault("respawn", False)  # marl_drive's default, so that both see the same episodes
    return sb3_vec_env(**kwargs, num_envs=int(cfg.env.num_envs))


def train_sb3(cfg, out_dir: Path, route: str = "sb3") -> dict:
    """Train SB3 PPO on the config's env, on sb3_vec_env (`route="sb3"`) or through SuperSuit
    (`"sb3_supersuit"`); returns counts, timings and the saved model path."""
    import torch

    sb3, _ = require_sb3()
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.utils import set_random_seed

    set_random_seed(int(cfg.seed))
    torch.set_num_threads(int(cfg.torch_threads))
    n = int(cfg.env.n_agents)
    marks = []  # (agent-steps, time) at the start of each rollout = the end of the previous iteration

    class Marks(BaseCallback):
        def _on_rollout_start(self) -> None:
            marks.append((self.model.num_timesteps, time.perf_counter()))

        def _on_step(self) -> bool:
            return True

    t0, c0 = time.perf_counter(), time.process_time()
    if route == "sb3":
        venv, scenes, seed = make_native_vec_env(cfg), int(cfg.env.num_envs), int(cfg.seed)
    else:
        venv, original = make_sb3_vec_env(cfg)
        original.close()  # the unused original (never reset: no SUMO); the vec env holds a copy
        # PPO(seed=...) would call venv.seed(), which SuperSuit's ConcatVecEnv lacks: seeded above
        # (torch, numpy, random); the env is seeded by make_env(seed=...)
        scenes, seed = 1, None
    try:
        model = sb3.PPO("MlpPolicy", venv, device="cpu", verbose=0, seed=seed, **sb3_hyperparameters(cfg, scenes))
        model.learn(total_timesteps=int(cfg.collector.total_frames) * n, callback=Marks())
        marks.append((model.num_timesteps, time.perf_counter()))
    finally:
        venv.close()
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    path = out_dir / "sb3_ppo.zip"
    model.save(path)
    steady = _steady(marks[1:])
    return {
        "agent_steps": int(model.num_timesteps),
        "env_steps": int(model.num_timesteps) // n,
        "train_wall_s": wall,
        "train_cpu_s": cpu,
        "steady_agent_steps_per_s": steady,
        "model": str(path),
    }


def sb3_policy(model, env):
    """A TensorDict policy for marl_drive's TorchRL `env` (what run_episodes drives): every
    slot's observation flattened as in training (`gymnasium.spaces.flatten` of the same
    Dict space), one deterministic SB3 forward for all egos."""
    import gymnasium
    import numpy as np
    import torch

    space = env.core.observation_space
    dtype = env.action_spec[("agents", "action")].dtype

    def to_numpy(tree):
        return {k: to_numpy(v) if isinstance(v, dict) else v.numpy() for k, v in tree.items()}

    def policy(td):
        obs = to_numpy(td.get(("agents", "observation")).to_dict())
        flat = np.stack([gymnasium.spaces.flatten(space, _index(obs, i)) for i in range(env.n_agents)])
        actions, _ = model.predict(flat, deterministic=True)
        td.set(("agents", "action"), torch.as_tensor(np.asarray(actions), dtype=dtype))
        return td

    return policy


def _index(tree: dict, i: int) -> dict:
    return {k: _index(v, i) if isinstance(v, dict) else v[i] for k, v in tree.items()}


# -- marl_drive ---------------------------------------------------------------------------
def train_marl_drive(cfg) -> dict:
    from marl_drive.train import ppo, train_from_config  # noqa: F401 - imported before the clock, as SB3 is

    n = int(cfg.env.n_agents)
    t0, c0, k0 = time.perf_counter(), time.process_time(), _children_cpu()
    result = train_from_config(cfg)  # its worker processes (if any) have ended when it returns
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0 + _children_cpu() - k0
    rows = list(csv.reader((Path(cfg.run_dir) / "csv" / "scalars" / "elapsed_s.csv").read_text().splitlines()))
    marks = [(int(r[0]) * n, float(r[1])) for r in rows]  # (agent-steps, s) at the end of each iteration
    frames = int(result["counters"].frames)
    return {
        "env_steps": frames,
        "agent_steps": frames * n,
        "train_wall_s": wall,
        "train_cpu_s": cpu,
        "steady_agent_steps_per_s": _steady(marks),
        "run_dir": str(cfg.run_dir),
    }


def _children_cpu() -> float:
    """User + system seconds of this process' ended child processes (collection workers)."""
    import resource

    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _steady(marks: list[tuple[int, float]]) -> float | None:
    """Agent-steps/s between the first and the last mark (None with fewer than two)."""
    if len(marks) < 2 or marks[-1][1] <= marks[0][1]:
        return None
    return (marks[-1][0] - marks[0][0]) / (marks[-1][1] - marks[0][1])


# -- evaluation (the same for both) -------------------------------------------------------
def episode_seeds(args) -> list[int]:
    """First episode seed per evaluation seed, as `marl-drive eval`: with no --eval-seeds the
    default of a checkpoint (training seed + 10000), else 1000 * s for each s (one: s)."""
    if not args.eval_seeds:
        return [args.seed + 10_000]
    return [1000 * s for s in args.eval_seeds] if len(args.eval_seeds) > 1 else [args.eval_seeds[0]]


def evaluate(cfg, make_policy, args) -> dict:
    """run_episodes + summarise over every evaluation seed with `make_policy(env)`."""
    from marl_drive.train import common

    env = common.spec_env(cfg)
    results = []
    try:
        policy = make_policy(env)
        for first in episode_seeds(args):
            got, _ = common.run_episodes(env, policy, args.episodes, seed=first)
            results += [{**r, "episode_seed": first + r["episode"]} for r in got]
    finally:
        env.close()
    return {**common.summarise(results), "episode_seeds": [r["episode_seed"] for r in results]}


# -- one setup, start to end ----------------------------------------------------------------
def run_setup(setup: str, args, work: Path) -> dict:
    """Train `setup` (one of SETUPS) and evaluate it; one row of the table."""
    from marl_drive.train import common

    extra = {
        "marl_drive_prefetch": ("collector.isolate=true", "collector.prefetch=true"),
        "marl_drive_async": ("collector.isolate=true", "collector.sync=false"),
    }.get(setup, ())
    cfg = make_config(args, run_dir=str(work / f"{setup}-run"), extra=extra)
    if setup.startswith("marl_drive"):
        row = train_marl_drive(cfg)
        state = common.load_checkpoint(row["run_dir"])
        summary = evaluate(cfg, lambda env: common.eval_policy(state, env), args)
    elif setup in ("sb3", "sb3_supersuit"):
        sb3, _ = require_sb3()
        out = Path(cfg.run_dir)
        out.mkdir(parents=True, exist_ok=True)
        row = train_sb3(cfg, out, setup)
        model = sb3.PPO.load(row["model"], device="cpu")
        summary = evaluate(cfg, lambda env: sb3_policy(model, env), args)
    else:
        raise ValueError(f"setup {setup!r}: choose one of {SETUPS}")
    n = int(cfg.env.n_agents)
    wall = row["train_wall_s"]
    steady = row["steady_agent_steps_per_s"]
    overall = summary["overall"]
    return {
        "setup": setup,
        **row,
        "env_steps_per_s": row["env_steps"] / wall,
        "agent_steps_per_s": row["agent_steps"] / wall,
        "agent_steps_per_cpu_s": row["agent_steps"] / row["train_cpu_s"],
        "steady_env_steps_per_s": steady / n if steady else None,
        "steady_agent_steps_per_s": steady,
        "success": overall["success"],
        "collision": overall["collision"],
        "off_road": overall["off_road"],
        "return": overall["return"],
        "route_completion": overall["route_completion"],
        "ci95": summary["ci95"],
        "wilson95": summary["wilson95"],
        "eval_episodes": summary["episodes"],
        "episode_seeds": summary["episode_seeds"],
    }


def compare(args, *, isolate: bool = True) -> dict:
    """Every setup, one after the other; each in a subprocess of its own unless isolate=False
    (then in this process, one after the other: libsumo allows one simulation at a time)."""
    require_sb3()
    cfg = make_config(args)  # validates everything before anything trains
    rows = []
    with tempfile.TemporaryDirectory(prefix="sb3_compare-") as tmp:
        work = Path(tmp)
        for setup in args.setups:
            print(f"training {setup} ...", file=sys.stderr, flush=True)
            if isolate:
                out = work / f"{setup}.json"
                cmd = [
                    sys.executable,
                    str(Path(__file__).resolve()),
                    *_argv(args),
                    "--setup",
                    setup,
                    "--setup-out",
                    str(out),
                    "--work",
                    str(work),
                ]
                subprocess.run(cmd, check=True)
                rows.append(json.loads(out.read_text()))
            else:
                rows.append(run_setup(setup, args, work))
    hp = sb3_hyperparameters(cfg, int(cfg.env.num_envs))
    hp["policy_kwargs"] = {**hp["policy_kwargs"], "activation_fn": "Tanh", "features_extractor_class": "symlog"}
    return {
        "scenario": args.scenario,
        "n_agents": args.agents,
        "seed": args.seed,
        "env_overrides": args.env or [],
        "num_envs": args.num_envs,
        "budget": {"env_steps": args.frames, "agent_steps": args.frames * args.agents},
        "eval": {"episodes_per_seed": args.episodes, "first_episode_seeds": episode_seeds(args)},
        "marl_drive_config": {
            "algo": dict(cfg.algo),
            "model": dict(cfg.model),
            "frames_per_batch": int(cfg.collector.frames_per_batch),
            "torch_threads": int(cfg.torch_threads),
        },
        "sb3_ppo_kwargs": hp,
        "sb3_supersuit_n_steps": int(cfg.collector.frames_per_batch),
        "versions": _versions(),
        "machine": platform.machine(),
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "results": rows,
    }


def _argv(args) -> list[str]:
    out = [
        "--scenario",
        args.scenario,
        "--agents",
        str(args.agents),
        "--frames",
        str(args.frames),
        "--seed",
        str(args.seed),
        "--episodes",
        str(args.episodes),
    ]
    if args.eval_seeds:
        out += ["--eval-seeds", *map(str, args.eval_seeds)]
    if args.num_envs > 1:
        out += ["--num-envs", str(args.num_envs)]
    if args.frames_per_batch:
        out += ["--frames-per-batch", str(args.frames_per_batch)]
    if args.minibatch:
        out += ["--minibatch", str(args.minibatch)]
    for kv in args.env or ():
        out += ["--env", kv]
    return out


def _versions() -> dict:
    out = {}
    for name in VERSIONS:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def table(report: dict) -> str:
    fmt = lambda v, spec: "-" if v is None else format(v, spec)  # noqa: E731
    lines = [
        f"{report['scenario']}, {report['n_agents']} egos, seed {report['seed']}: budget "
        f"{report['budget']['env_steps']} env steps = {report['budget']['agent_steps']} agent-steps; "
        f"evaluation {report['results'][0]['eval_episodes']} episodes (deterministic)",
        f"{'setup':>13} {'env steps':>9} {'agent steps':>11} {'train s':>7} {'cpu s':>6} {'env st/s':>8} "
        f"{'agent st/s':>10} {'steady ag/s':>11} {'ag st/cpu s':>11} {'success':>7} {'collision':>9} "
        f"{'off_road':>8} {'return':>7}",
    ]
    for r in report["results"]:
        lines.append(
            f"{r['setup']:>13} {r['env_steps']:>9} {r['agent_steps']:>11} {r['train_wall_s']:>7.1f} "
            f"{r['train_cpu_s']:>6.1f} {r['env_steps_per_s']:>8.0f} {r['agent_steps_per_s']:>10.0f} "
            f"{fmt(r['steady_agent_steps_per_s'], '11.0f'):>11} {r['agent_steps_per_cpu_s']:>11.0f} "
            f"{r['success']:>7.2f} {r['collision']:>9.2f} {r['off_road']:>8.2f} {r['return']:>7.1f}"
        )
    return "\n".join(lines)


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenario", default="merge")
    parser.add_argument("--agents", type=int, default=4)
    parser.add_argument("--frames", type=int, default=20_000, help="budget in env steps (x agents = agent-steps)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--episodes", type=int, default=10, help="evaluation episodes per evaluation seed")
    parser.add_argument(
        "--eval-seeds",
        type=int,
        nargs="+",
        default=None,
        help="as marl-drive eval seeds=[...] (default: one, the training seed + 10000)",
    )
    parser.add_argument(
        "--frames-per-batch",
        type=int,
        default=None,
        help="env steps per PPO iteration (default: collector.frames_per_batch)",
    )
    parser.add_argument(
        "--minibatch", type=int, default=None, help="env steps per minibatch (default: algo.minibatch_size)"
    )
    parser.add_argument(
        "--num-envs",
        type=int,
        default=1,
        help="marl_drive and sb3 (sb3_vec_env): scenes in the one simulation (env.num_envs); a frame "
        "is one step of one scene, so the budget in agent-steps stays the same. SB3 + SuperSuit "
        "keeps one env: libsumo allows one simulation per process",
    )
    parser.add_argument(
        "--env",
        action="append",
        metavar="KEY=VALUE",
        help="an environment setting or scenario parameter for both (env.overrides), e.g. "
        "--env safety=off --env episode_steps=300; repeatable",
    )
    parser.add_argument("--setups", nargs="+", choices=SETUPS, default=list(SETUPS), help="which setups to run")
    parser.add_argument("--out", default=str(DEFAULT_OUT))
    parser.add_argument("--setup", choices=SETUPS, help=argparse.SUPPRESS)  # internal: run one setup
    parser.add_argument("--setup-out", help=argparse.SUPPRESS)
    parser.add_argument("--work", help=argparse.SUPPRESS)
    return parser.parse_args(argv)


def main(argv=None) -> None:
    args = parse_args(argv)
    if args.setup:  # a subprocess of compare(): one setup, its row as JSON
        row = run_setup(args.setup, args, Path(args.work))
        Path(args.setup_out).write_text(json.dumps(row))
        return
    report = compare(args)
    print(table(report))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(report, indent=2))
    print(f"written: {args.out}")


if __name__ == "__main__":
    main()

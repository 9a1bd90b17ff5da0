"""Training configs: Hydra YAML in `marl_drive/configs/`, each group validated by a dataclass schema.

The presets ship inside the package (package data), so a wheel trains as a clone does.
Users add presets of their own from config folders searched after ours (`config_dirs=`,
`marl-drive ... --config-dir DIR`, or `$MARL_DRIVE_CONFIG_DIR`): `scenario=my_highway` then
picks `DIR/scenario/my_highway.yaml`. The schemas are registered in Hydra's ConfigStore and
every YAML names its schema in its defaults list, so an unknown key or a wrong type is an
error naming it. `compose(argv)` turns `key=value` overrides into a validated config; it is
what `marl-drive train`, the `python -m marl_drive.train.<algo>` scripts and Python callers
all use.
"""

from __future__ import annotations

import ast
import dataclasses
import difflib
import inspect
import io
import math
import os
import re
import textwrap
import tokenize
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from hydra import compose as hydra_compose
from hydra import initialize_config_dir
from hydra.core.config_store import ConfigStore
from hydra.errors import HydraException
from omegaconf import DictConfig, ListConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from ..constants import LANE_ACTIONS, MAX_STEERING_RATE, action_space
from ..errors import ConfigError  # noqa: F401 - re-exported: train.config.ConfigError

ALGOS = ("dqn", "ppo", "sac")
BACKENDS = ("local", "ray")
# preset groups; algo_scenario is not chosen but picked: ALGO_SCENARIO.yaml where it exists (train.yaml)
GROUPS = ("algo", "scenario", "model", "logger", "algo_scenario")
# the built-in presets: package data (marl_drive/configs), in a clone and in an installed wheel
CONFIG_DIR = Path(str(resources.files("marl_drive") / "configs"))
# the user's config folders, searched after ours (os.pathsep between several)
CONFIG_DIR_ENV = "MARL_DRIVE_CONFIG_DIR"
# why a DQN policy cannot be evaluated with drawn actions (training, `marl-drive eval`, studies)
DQN_DRAWS_NOTHING = "a DQN policy is the argmax of its Q-values, with no distribution to draw actions from"


@dataclass
class ScenarioConfig:
    """The road network and its traffic."""

    name: str = "loop"  # a built-in scenario or a path to a .net.xml / .sumocfg
    params: dict[str, Any] = field(default_factory=dict)  # scenario parameters, e.g. {density: 20}


@dataclass
class EnvConfig:
    """The driving environment the egos learn in."""

    n_agents: int = 1  # egos (learning agents) per scene
    num_envs: int = 1  # scenes in each worker's simulation (> 1: the env is batched (num_envs,))
    action: str = "lane"  # lane (discrete lane changes), continuous or actuator_dynamic (acceleration, steering)
    observations: list[str] = field(  # from ego, neighbors, waypoints, events, signals, junction_foes,
        #                                     time_left, occupancy_grid, drivable_area, top_down_rgb
        default_factory=lambda: ["ego", "neighbors", "waypoints", "events"]
    )
    overrides: dict[str, Any] = field(default_factory=dict)  # marl_drive.envs.EnvConfig settings, e.g. {safety: "off"}
    factory: str | None = None  # "pkg.mod:make_env": train on any PettingZoo ParallelEnv it returns, not a scenario
    factory_kwargs: dict[str, Any] = field(default_factory=dict)  # keyword arguments of env.factory


@dataclass
class ModelConfig:
    """The networks: MLPs over the vector observations, CNNs for image ones."""

    share_params: bool = True  # one network for every ego (false: a network per ego)
    hidden: int = 128  # units per hidden layer
    depth: int = 2  # hidden layers
    cnn_channels: int = 16  # channels of the image encoders (image observations only)
    init_action: list[float] | None = None  # continuous actions: the actor's most likely action
    #                                         before training, one value per dimension in its units (e.g.
    #                                         [0.5, 0.05, 0.0]: half throttle, little brake); null: the box centre
    action_low: list[float] | None = None  # continuous actions: the actor's own lower bounds, wider than the
    #                                        env's; its draws are clamped to the env's box (e.g. [0, -1, -1]: a
    #                                        brake drawn below 0 is no brake); null: the env's
    action_high: list[float] | None = None  # the same for the upper bounds; null: the env's


@dataclass
class CollectorConfig:
    """Collection of experience: how much, in which processes."""

    total_frames: int = 100_000  # env steps (each holds n_agents agent-steps)
    frames_per_batch: int = 1_000  # env steps collected per training iteration
    workers: int = 1  # local: k worker processes (one SUMO each); ray: k actors
    isolate: bool = True  # local, 1 worker: in a worker process (a SUMO crash kills it, and it is
    #                       replaced, not the learner); false: in the learner's own process
    backend: str = "local"  # local (this machine's processes) or ray (Ray actors, see `ray`)
    sync: bool = True  # local workers: false lets them collect the next batch while the learner
    #                    updates (a batch then comes from the weights of the iteration before)
    prefetch: bool = False  # local workers: collect the next batch while the learner updates, each batch
    #                         whole from the weights of the iteration before (repeatable, unlike sync=false)
    max_worker_restarts: int = 20  # dead collection workers replaced before the run gives up


@dataclass
class RayConfig:
    """Collection on Ray (`collector.backend=ray`): one actor per `collector.workers`."""

    address: str | None = None  # null: start a local Ray instance of the run's own ($RAY_ADDRESS set:
    #                             join that cluster); HOST:PORT: join that cluster
    num_cpus: int | None = None  # CPUs of the local instance (null: all); ignored with an address
    num_cpus_per_worker: float = 1.0  # CPUs each collection actor reserves
    num_gpus_per_worker: float = 0.0  # GPUs each collection actor reserves
    envs_per_worker: int = 1  # > 1: each actor steps that many env processes (one SUMO each)
    log_to_driver: bool = False  # print the actors' stdout/stderr in this process
    start_timeout_s: float | None = 120.0  # cluster too small for the actors that long: an error (null: wait)


@dataclass
class BufferConfig:
    """Where the off-policy replay buffer lives: with the learner, or in a Ray actor."""

    backend: str = "local"  # local or ray
    num_cpus: float = 0.0  # CPUs reserved for the buffer actor (ray)
    prioritized: bool = False  # prioritised replay: transitions drawn by TD error (DQN, SAC; local buffer)
    alpha: float = 0.6  # prioritised replay: how strongly the TD error decides (0: uniform)
    beta: float = 0.4  # prioritised replay: importance-sampling correction of the loss (1: full)


@dataclass
class LoggerConfig:
    """Metrics and progress: wandb (offline) and CSV under run_dir; progress on stderr."""

    wandb: bool = True  # offline: <run_dir>/wandb/offline-run-*, `wandb sync` uploads later
    csv: bool = True  # <run_dir>/csv/scalars/<metric>.csv (step = frames, value)
    project: str = "marl_drive"  # the wandb project
    progress_bar: bool = True  # a tqdm bar; false: a progress line per iteration (at most one per 2 s)


@dataclass
class TrainEvalConfig:
    """Evaluation during training, in a separate process beside it (marl_drive/eval/periodic.py)."""

    every: int = 0  # iterations between evaluations of the current checkpoint; 0: none
    episodes: int = 2  # episodes per evaluation
    deterministic: bool = True  # the policy's most likely action; false: actions drawn from it (not for dqn)
    video: bool = True  # a GIF of the first episode: <run_dir>/eval/iter_N/episode.gif and wandb eval/video
    record: bool = False  # also record every evaluated episode (<run_dir>/eval/iter_N/recordings)


@dataclass
class LossConfig:
    """The algorithm's loss: reweighted terms and terms of your own (marl_drive.losses)."""

    weights: dict[str, float] = field(default_factory=dict)  # factors of the algorithm's terms: {loss_entropy: 2.0}
    extra_terms: list[Any] = field(default_factory=list)  # [{target: pkg.mod.fn, weight: 0.1, kwargs: {}}]


@dataclass
class AlgoBase:
    """Keys every algorithm has."""

    name: str = "?"  # the algorithm (set by the algo= preset)
    gamma: float = 0.99  # discount factor
    lr: float = 3e-4  # Adam learning rate
    max_grad_norm: float = 1.0  # gradients clipped to this global norm
    lr_anneal: bool = False  # the learning rate falls linearly from algo.lr towards 0 over collector.total_frames


@dataclass
class DQNConfig(AlgoBase):
    """Double DQN (lane actions only)."""

    name: str = "dqn"
    lr: float = 5e-4
    buffer_size: int = 50_000  # transitions; each holds every ego's observation twice
    batch_size: int = 128  # transitions per update
    updates_per_batch: int = 8  # optimiser updates per collected batch
    warmup_frames: int = 500  # random actions before learning starts
    eps_init: float = 1.0  # epsilon-greedy: exploration rate at the start
    eps_end: float = 0.05  # epsilon-greedy: exploration rate after the annealing
    eps_anneal_frames: int = 20_000  # frames over which epsilon falls linearly
    target_update_interval: int = 100  # optimiser updates between hard target copies (N^-)
    double_dqn: bool = True  # the online network's argmax, scored by the target network
    n_steps: int = 1  # n-step returns: each target sums up to n rewards of the ego, cut at its done
    max_grad_norm: float = 10.0


@dataclass
class PPOConfig(AlgoBase):
    """Clipped PPO with GAE: IPPO, or MAPPO with a centralised critic."""

    name: str = "ppo"
    lmbda: float = 0.95  # GAE lambda
    clip_epsilon: float = 0.2  # the clipped objective's ratio bound
    entropy_coeff: float = 0.01  # entropy bonus (0: no loss_entropy term)
    critic_coeff: float = 1.0  # factor of the value loss
    epochs: int = 4  # passes over each collected batch
    minibatch_size: int = 256  # env steps per minibatch
    normalize_advantage: bool = True  # over live egos only
    centralised_critic: bool = False  # MAPPO: each ego's value sees every live ego's observation


@dataclass
class SACConfig(AlgoBase):
    """SAC (continuous) or discrete SAC (lane actions): twin Q, learned alpha."""

    name: str = "sac"
    buffer_size: int = 50_000  # transitions in the replay buffer
    batch_size: int = 256  # transitions per update
    updates_per_batch: int = 8  # optimiser updates per collected batch
    warmup_frames: int = 500  # no updates before; random actions (an actor with a box of its own: its draws)
    tau: float = 0.005  # soft target update rate
    alpha_init: float = 1.0  # initial entropy temperature (learned)
    alpha_lr: float | None = None  # the temperature's Adam learning rate; null: algo.lr
    target_entropy: float | None = None  # entropy (nats) the temperature holds; null: -(action dims), lane 0.98 ln 4
    centralised_critic: bool = False  # the critics see every live ego's observation
    n_steps: int = 1  # n-step returns: each target sums up to n rewards of the ego, cut at its done


@dataclass
class TrainConfig:
    """The training run as a whole (top-level keys)."""

    algo: Any = None  # the algorithm's section: a preset of configs/algo (algo=dqn, ppo, mappo, sac)
    scenario: ScenarioConfig = field(default_factory=ScenarioConfig)
    env: EnvConfig = field(default_factory=EnvConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    collector: CollectorConfig = field(default_factory=CollectorConfig)
    logger: LoggerConfig = field(default_factory=LoggerConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    ray: RayConfig = field(default_factory=RayConfig)
    buffer: BufferConfig = field(default_factory=BufferConfig)
    eval: TrainEvalConfig = field(default_factory=TrainEvalConfig)
    seed: int = 0  # seeds torch, the envs (worker k: seed + 1000 k) and evaluation
    run_dir: str | None = None  # default: runs/<algo>-<scenario>-<time>
    resume: str | None = None  # a checkpoint file (or a run dir: its latest checkpoint)
    checkpoint_every: int = 10  # iterations; the last iteration is always saved
    keep_checkpoints: int = 3  # the newest checkpoints kept in <run_dir>/checkpoints
    device: str = "cpu"  # torch device of the networks and the env's tensors
    torch_threads: int = 1  # torch threads of the training process


def _register() -> None:
    cs = ConfigStore.instance()
    cs.store(name="train_schema", node=TrainConfig)
    for group, node in (("scenario", ScenarioConfig), ("model", ModelConfig), ("logger", LoggerConfig)):
        cs.store(group=group, name=f"{group}_schema", node=node)
    for name, node in (("dqn", DQNConfig), ("ppo", PPOConfig), ("sac", SACConfig)):
        cs.store(group="algo", name=f"{name}_schema", node=node)
    OmegaConf.register_new_resolver("lane_only", _lane_only, replace=True)


def _lane_only(action: str, value: Any) -> Any:
    """`${lane_only:${env.action},VALUE}` in a preset: VALUE with lane actions, else null (a
    preset's setting for discrete actions that has no meaning for a Box, such as SAC's
    target entropy in nats of a categorical policy)."""
    return value if action == "lane" else None


_register()


def user_config_dirs(config_dirs=()) -> list[Path]:
    """The user's config folders: `config_dirs`, then those of $MARL_DRIVE_CONFIG_DIR
    (os.pathsep between several). Each holds presets as GROUP/NAME.yaml (groups: algo,
    scenario, model, logger) and is searched after the built-in presets; a preset that has
    the name of a built-in one (or of one in an earlier folder) is an error, not a silent
    shadow."""
    given = [(str(d), "config_dirs") for d in config_dirs]
    given += [(d, f"${CONFIG_DIR_ENV}") for d in os.environ.get(CONFIG_DIR_ENV, "").split(os.pathsep) if d]
    seen = {
        group: {name: CONFIG_DIR / group / f"{name}.yaml" for name in _presets(CONFIG_DIR, group)} for group in GROUPS
    }
    out: list[Path] = []
    for raw, source in given:
        path = Path(raw).expanduser().resolve()
        if path == CONFIG_DIR.resolve() or path in out:
            continue
        if not path.is_dir():
            raise ConfigError(
                f"config folder {raw!r} (from {source}) is not a folder; give one that holds presets "
                f"as GROUP/NAME.yaml, GROUP one of {list(GROUPS)}"
            )
        if (path / "train.yaml").exists():
            raise ConfigError(
                f"{path / 'train.yaml'}: a config folder adds presets (GROUP/NAME.yaml), it cannot "
                "replace the primary config; set top-level keys as key=value overrides instead"
            )
        if not any((path / group).is_dir() for group in GROUPS):
            raise ConfigError(
                f"config folder {path} (from {source}) has none of the group folders "
                f"{[g + '/' for g in GROUPS]}; put presets in them, e.g. {path}/scenario/NAME.yaml"
            )
        for group in GROUPS:
            for name in _presets(path, group):
                if name in seen[group]:
                    raise ConfigError(
                        f"{path / group / (name + '.yaml')} has the name of the preset "
                        f"{seen[group][name]} ({group}={name}); rename yours"
                    )
                seen[group][name] = path / group / f"{name}.yaml"
        out.append(path)
    return out


def default_presets() -> dict[str, str]:
    """group -> the preset train.yaml's defaults list picks (`algo: ppo`, ...). Read
    unresolved: the optional algo_scenario entry is an interpolation, `${algo}_${scenario}`."""
    defaults: dict[str, str] = {}
    for item in OmegaConf.to_container(OmegaConf.load(CONFIG_DIR / "train.yaml").defaults, resolve=False):
        if isinstance(item, dict):
            defaults.update({str(k): str(v) for k, v in item.items()})
    return defaults


def preset_file(group: str, name: str, config_dirs=()) -> Path | None:
    """The YAML file of preset `group=name`: built-in or from a user's config folder."""
    for folder in (CONFIG_DIR, *user_config_dirs(config_dirs)):
        path = folder / group / f"{name}.yaml"
        if path.is_file():
            return path
    return None


def take_config_dirs(argv) -> list[str]:
    """Remove `--config-dir DIR` / `--config-dir=DIR` from command-line arguments and put the
    folders in front of $MARL_DRIVE_CONFIG_DIR, so that this process and the processes it
    starts (collection workers, study cells) see them; returns the other arguments."""
    argv, rest, dirs = list(argv), [], []
    i = 0
    while i < len(argv):
        arg = argv[i]
        if arg == "--config-dir":
            if i + 1 >= len(argv):
                raise ConfigError("--config-dir needs a folder: --config-dir DIR (presets as DIR/GROUP/NAME.yaml)")
            dirs.append(argv[i + 1])
            i += 2
            continue
        if arg.startswith("--config-dir="):
            dirs.append(arg.split("=", 1)[1])
        else:
            rest.append(arg)
        i += 1
    if dirs:
        user_config_dirs(dirs)  # a bad folder is an error now, before anything runs
        old = [d for d in os.environ.get(CONFIG_DIR_ENV, "").split(os.pathsep) if d]
        os.environ[CONFIG_DIR_ENV] = os.pathsep.join([str(Path(d).expanduser().resolve()) for d in dirs] + old)
    return rest


def compose(overrides=(), *, algo: str | None = None, config_dirs=()) -> DictConfig:
    """Validated config from `key=value` overrides (Hydra syntax); `algo` fixes the algorithm;
    `config_dirs` are folders of your own presets (see `user_config_dirs`)."""
    overrides = [str(o) for o in overrides]
    for o in overrides:
        if "=" not in o:
            raise ConfigError(f"argument {o!r} is not key=value (e.g. algo=ppo scenario=merge env.n_agents=4)")
    overrides = [_open_dict_override(o) for o in overrides]
    if algo is not None and not any(o.split("=", 1)[0] == "algo" for o in overrides):
        overrides = [f"algo={algo}"] + overrides
    dirs = user_config_dirs(config_dirs)
    for o in overrides:
        key, value = o.split("=", 1)
        if key in ("algo", "scenario") and value not in _options(key, dirs):
            what = "algorithm" if key == "algo" else "scenario config"
            hint = " (for your own network: scenario=custom scenario.name=PATH)" if key == "scenario" else ""
            where = f"; your presets go in a config folder as {key}/NAME.yaml (--config-dir DIR or ${CONFIG_DIR_ENV})"
            raise ConfigError(f"unknown {what} {value!r}; choose one of {sorted(_options(key, dirs))}{hint}{where}")
    if not (CONFIG_DIR / "train.yaml").is_file():
        raise ConfigError(
            f"the built-in presets {CONFIG_DIR} are missing: this marl_drive install is broken; "
            "reinstall it (pip install --force-reinstall marl_drive)"
        )
    if dirs:
        overrides.append("hydra.searchpath=[" + ",".join(f'"file://{d.as_posix()}"' for d in dirs) + "]")
    try:
        with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
            cfg = hydra_compose("train", overrides=overrides)
    except (HydraException, OmegaConfBaseException) as exc:
        lines = str(exc).splitlines()
        if exc.__cause__:
            detail = f" ({str(exc.__cause__).splitlines()[0]})"
        elif lines[0].endswith(":") and len(lines) > 1:  # "In 'algo/x': ... while composing config:" + the reason
            detail = f" {lines[1].strip()}"
        else:
            detail = ""
        hint = _unknown_key_hint(exc)
        raise ConfigError(f"bad training config: {lines[0]}{detail}{hint}") from None
    _validate(cfg)
    check(cfg)
    if algo is not None and cfg.algo.name != algo:
        raise ConfigError(
            f"this script trains {algo}, but algo selects {cfg.algo.name}; "
            "drop the algo= override or use `marl-drive train`"
        )
    return cfg


# simulator settings (marl_drive.envs.EnvConfig) that env.overrides does not take: the training
# config sets these itself (env.n_agents, env.num_envs, env.action, env.observations, seed), and
# reward_terms holds Python functions
ENV_OWN = ("n_agents", "num_envs", "action", "observations", "seed")
ENV_PYTHON_ONLY = ("reward_terms",)


def _unknown_key_hint(exc: BaseException, base: str = "") -> str:
    """The fix for an override of a key a schema lacks (omegaconf's error, which Hydra's
    wraps, names the key, its full path and the schema): the schema's nearest keys, and for a setting
    of the simulator's env (`env.safety=on`, `env.done_on.reached_max_steps=true`) the
    `env.overrides.` form it takes. `base` is the path of the node the schema checked."""
    cause = exc.__cause__ if exc.__cause__ is not None else exc  # Hydra's wraps omegaconf's
    key, full_key, schema = (getattr(cause, name, None) for name in ("key", "full_key", "object_type"))
    if not (isinstance(key, str) and isinstance(full_key, str) and dataclasses.is_dataclass(schema)):
        return ""
    full_key = base + full_key
    found = re.search(r"Could not override '([^']+)'", str(exc))  # the override's own path
    given = found.group(1) if found else None
    prefix = full_key.rsplit(".", 1)[0] + "." if "." in full_key else ""
    if prefix == "env.":
        from ..envs.config import EnvConfig as SimConfig

        if key == "seed":
            return "; the env's seed comes from the top-level key: seed=N"
        if key in {f.name for f in dataclasses.fields(SimConfig)} and key not in ENV_OWN + ENV_PYTHON_ONLY:
            rest = given[len(full_key) :] if given and given.startswith(full_key) else ""
            return f"; {key} is a setting of the simulator's env: pass it as env.overrides.{key}{rest}=VALUE"
    close = difflib.get_close_matches(key, [f.name for f in dataclasses.fields(schema)], n=3)
    return "; did you mean " + " or ".join(prefix + c for c in close) + "?" if close else ""


# dicts whose keys are the user's (scenario parameters, env settings, loss term weights):
# `scenario.params={density: 20}` or `scenario.params.density=20` may add keys to them
_OPEN_DICTS = ("scenario.params", "env.overrides", "env.factory_kwargs", "loss.weights")


def _open_dict_override(o: str) -> str:
    """A key of an open dict is set whether a preset has set it or not (`++`): `+KEY=`, which
    Hydra refuses where a preset (scenario/intersection.yaml) has the key, works as `KEY=`."""
    key, value = o.split("=", 1)
    bare = key.lstrip("+")
    if any(bare == d or bare.startswith(d + ".") for d in _OPEN_DICTS):
        return f"++{bare}={value}"
    return o


def _validate(cfg: DictConfig) -> None:
    """Check every section against its schema: Hydra lets `+key=...` through otherwise."""
    algo_schema = {"dqn": DQNConfig, "ppo": PPOConfig, "sac": SACConfig}.get(cfg.algo.get("name"))
    if algo_schema is None:
        raise ConfigError(f"algo.name={cfg.algo.get('name')!r}; choose one of {list(ALGOS)}")
    rest = {k: v for k, v in cfg.items() if k != "algo"}
    for where, schema, node in (("algo", algo_schema, cfg.algo), ("config", TrainConfig, rest)):
        try:
            plain = OmegaConf.to_container(OmegaConf.create(node))  # drops the node's own schema
            OmegaConf.merge(OmegaConf.structured(schema), plain)
        except OmegaConfBaseException as exc:
            hint = _unknown_key_hint(exc, "algo." if where == "algo" else "")
            raise ConfigError(f"bad training config ({where}): {str(exc).splitlines()[0]}{hint}") from None


def _presets(folder: Path, group: str) -> list[str]:
    return sorted(p.stem for p in (folder / group).glob("*.yaml"))


def _options(group: str, dirs=None) -> set[str]:
    """The presets of `group`: built-in and from the user's config folders."""
    dirs = user_config_dirs() if dirs is None else dirs
    return {name for folder in (CONFIG_DIR, *dirs) for name in _presets(folder, group)}


def check(cfg: DictConfig) -> None:
    """Value checks the types cannot express; raised before any simulation starts."""
    c, a = cfg.collector, cfg.algo
    if a.name not in ALGOS:
        raise ConfigError(f"algo.name={a.name!r}; choose one of {list(ALGOS)}")
    for key in ("total_frames", "frames_per_batch", "workers"):
        if c[key] < 1:
            raise ConfigError(f"collector.{key}={c[key]}: must be at least 1")
    if c.frames_per_batch % c.workers:
        raise ConfigError(
            f"collector.frames_per_batch={c.frames_per_batch} must be a multiple of collector.workers={c.workers}"
        )
    if cfg.env.num_envs < 1:
        raise ConfigError(f"env.num_envs={cfg.env.num_envs}: must be at least 1")
    if c.frames_per_batch % (c.workers * cfg.env.num_envs):
        raise ConfigError(
            f"collector.frames_per_batch={c.frames_per_batch} must be a multiple of collector.workers x "
            f"env.num_envs = {c.workers * cfg.env.num_envs} (a frame is one step of one scene)"
        )
    if c.backend not in BACKENDS:
        raise ConfigError(f"collector.backend={c.backend!r}; choose one of {list(BACKENDS)}")
    if cfg.buffer.backend not in BACKENDS:
        raise ConfigError(f"buffer.backend={cfg.buffer.backend!r}; choose one of {list(BACKENDS)}")
    if cfg.buffer.backend == "ray" and a.name == "ppo":
        raise ConfigError("buffer.backend=ray: PPO keeps no replay buffer; use it with algo=dqn or algo=sac")
    if cfg.buffer.prioritized:
        if a.name == "ppo":
            raise ConfigError("buffer.prioritized=true: PPO keeps no replay buffer; use it with algo=dqn or algo=sac")
        if cfg.buffer.backend == "ray":
            raise ConfigError(
                "buffer.prioritized=true needs the learner's own buffer (its priorities follow every "
                "update): set buffer.backend=local, or buffer.prioritized=false (the intersection presets of "
                "DQN and SAC turn it on)"
            )
        if not cfg.buffer.alpha >= 0.0 or not 0.0 <= cfg.buffer.beta <= 1.0:
            raise ConfigError(
                f"buffer.alpha={cfg.buffer.alpha}, buffer.beta={cfg.buffer.beta}: alpha must be at least 0 "
                "(0 draws uniformly) and beta within [0, 1]"
            )
    if a.get("n_steps", 1) < 1:
        raise ConfigError(f"algo.n_steps={a.n_steps}: must be at least 1 (1 is the one-step TD target)")
    if a.get("n_steps", 1) > 1 and a.get("centralised_critic", False):
        raise ConfigError(
            f"algo.n_steps={a.n_steps} with algo.centralised_critic=true: each ego's window ends at its own "
            "step, so the egos' next observations a centralised critic reads together would be of different "
            "times; use algo.n_steps=1 with it (the intersection presets of DQN and SAC set 3)"
        )
    for key in ("lr", "alpha_lr"):
        value = a.get(key)
        if value is not None and not (math.isfinite(value) and value >= 0):
            raise ConfigError(f"algo.{key}={value}: a learning rate must be a finite number, at least 0 (e.g. 3e-4)")
    if a.name == "sac" and a.get("target_entropy") is not None and cfg.env.get("action", "lane") == "lane":
        top = math.log(len(LANE_ACTIONS))  # a uniform policy's entropy
        if not 0.0 <= a.target_entropy < top:
            raise ConfigError(
                f"algo.target_entropy={a.target_entropy}: with lane actions it must be from 0 to below "
                f"ln({len(LANE_ACTIONS)}) = {top:.3f} nats (a policy's entropy cannot exceed a uniform one's)"
            )
    from ..collectors import collects_in_learner

    local_workers = c.backend == "local" and not collects_in_learner(cfg)
    if not c.sync and not local_workers:
        raise ConfigError(
            "collector.sync=false needs worker processes that collect while the learner updates: "
            "collector.backend=local with collector.isolate=true or collector.workers>1"
        )
    if c.prefetch and not (local_workers and c.sync):
        raise ConfigError(
            "collector.prefetch=true needs worker processes that take weights between batches: "
            "collector.backend=local with collector.isolate=true or collector.workers>1, and "
            "collector.sync=true (sync=false already collects while the learner updates)"
        )
    if c.max_worker_restarts < 0:
        raise ConfigError(f"collector.max_worker_restarts={c.max_worker_restarts}: must be 0 or more")
    if cfg.eval.every < 0 or cfg.eval.episodes < 1:
        raise ConfigError(
            f"eval.every={cfg.eval.every}, eval.episodes={cfg.eval.episodes}: every must be 0 (no "
            "evaluation) or more, episodes at least 1"
        )
    if cfg.eval.every > 0 and not cfg.eval.deterministic and cfg.algo.name == "dqn":
        raise ConfigError(f"eval.deterministic=false with algo=dqn: {DQN_DRAWS_NOTHING}; leave eval.deterministic=true")
    r = cfg.ray
    if r.envs_per_worker < 1:
        raise ConfigError(f"ray.envs_per_worker={r.envs_per_worker}: must be at least 1")
    if r.num_cpus_per_worker < 0 or r.num_gpus_per_worker < 0:
        raise ConfigError(
            f"ray.num_cpus_per_worker={r.num_cpus_per_worker}, ray.num_gpus_per_worker="
            f"{r.num_gpus_per_worker}: must not be negative"
        )
    if r.start_timeout_s is not None and r.start_timeout_s <= 0:
        raise ConfigError(
            f"ray.start_timeout_s={r.start_timeout_s}: must be positive, or null to wait until the cluster has room"
        )
    if c.backend == "ray" and c.frames_per_batch % (c.workers * r.envs_per_worker):
        raise ConfigError(
            f"collector.frames_per_batch={c.frames_per_batch} must be a multiple of collector.workers x "
            f"ray.envs_per_worker = {c.workers * r.envs_per_worker}"
        )
    if "ray" in (c.backend, cfg.buffer.backend):
        from ..collectors.ray import require_ray

        require_ray(f"collector.backend={c.backend}, buffer.backend={cfg.buffer.backend}")
    check_factory(cfg)
    if a.name == "dqn" and cfg.env.action != "lane" and not cfg.env.get("factory"):
        raise ConfigError(
            f"DQN needs discrete lane actions, but env.action={cfg.env.action!r}; "
            "use env.action=lane, or algo=ppo / algo=sac for continuous actions"
        )
    init = cfg.model.get("init_action")
    if init is not None:
        space = _continuous_actor_space(cfg, a.name, f"model.init_action={list(init)}", "the starting action")
        values = _floats(init)
        if len(values) != space.shape[0] or not all(
            math.isfinite(v) and lo <= v <= hi for v, lo, hi in zip(values, space.low, space.high, strict=False)
        ):
            raise ConfigError(
                f"model.init_action={list(init)}: give {space.shape[0]} numbers, one per action dimension "
                f"of env.action={cfg.env.action}, from {space.low.tolist()} to {space.high.tolist()}"
            )
    check_actor_box(cfg, a.name)
    if cfg.checkpoint_every < 1:
        raise ConfigError(f"checkpoint_every={cfg.checkpoint_every}: must be at least 1")
    for key in cfg.env.get("overrides") or {}:
        if key in ENV_OWN:
            own = "seed=N" if key == "seed" else f"env.{key}=VALUE"
            raise ConfigError(f"env.overrides.{key}: the training config sets {key} itself; give {own} instead")
        if key in ENV_PYTHON_ONLY:
            raise ConfigError(
                f"env.overrides.{key}: it takes Python functions, which a config cannot hold; "
                "point env.factory=pkg.mod:make_env at a function of yours that returns "
                "marl_drive.make_env(..., reward_terms=...)"
            )
    check_loss(cfg)


def _continuous_actor_space(cfg: DictConfig, algo: str, setting: str, what: str):
    """The env's Box action space, for `setting` (e.g. "model.init_action=[..]"), `what` of a
    continuous actor; a ConfigError where this run has none (lane actions, DQN, a user's env)."""
    if cfg.env.get("factory") or cfg.env.action == "lane" or algo == "dqn":
        raise ConfigError(
            f"{setting}: {what} of a continuous actor; this run has "
            f"{'env.factory' if cfg.env.get('factory') else 'env.action=' + str(cfg.env.action)} and "
            f"algo={algo}: drop {setting.split('=')[0]}, or use env.action=continuous with ppo or sac"
        )
    rate = (cfg.env.get("overrides") or {}).get("max_steering_rate", MAX_STEERING_RATE)
    return action_space(str(cfg.env.action), float(rate))


def _floats(values) -> list[float]:
    """`values` as floats; [] where they are not numbers."""
    try:
        return [float(v) for v in values]
    except (TypeError, ValueError):
        return []


def check_actor_box(cfg: DictConfig, algo: str) -> None:
    """model.action_low / action_high: a Box actor (continuous actions, PPO or SAC) and
    bounds that hold the env's box, one per action dimension."""
    for key in ("action_low", "action_high"):
        values = cfg.model.get(key)
        if values is None:
            continue
        space = _continuous_actor_space(cfg, algo, f"model.{key}={list(values)}", "the box")
        env_bound = space.low if key == "action_low" else space.high
        numbers = _floats(values)
        holds = (lambda v, b: v <= b) if key == "action_low" else (lambda v, b: v >= b)
        if len(numbers) != space.shape[0] or not all(
            math.isfinite(v) and holds(v, b) for v, b in zip(numbers, env_bound, strict=False)
        ):
            side = "at most" if key == "action_low" else "at least"
            raise ConfigError(
                f"model.{key}={list(values)}: give {space.shape[0]} finite numbers, one per action dimension "
                f"of env.action={cfg.env.action}, each {side} the env's {env_bound.tolist()} (the actor's box "
                "holds the env's; its draws are clamped to the env's box)"
            )


def check_factory(cfg: DictConfig) -> None:
    """`env.factory` (a user's PettingZoo env) excludes what only marl_drive's scenarios have."""
    factory = cfg.env.get("factory")
    if not factory:
        if cfg.env.get("factory_kwargs"):
            raise ConfigError("env.factory_kwargs is set but env.factory is not: give env.factory=pkg.mod:make_env")
        return
    if cfg.env.num_envs != 1:
        raise ConfigError(
            f"env.num_envs={cfg.env.num_envs} with env.factory={factory}: scenes are for marl_drive's "
            "own scenarios; run more copies of your env with collector.workers=k"
        )
    if cfg.env.overrides or cfg.scenario.params:
        raise ConfigError(
            f"env.overrides / scenario.params with env.factory={factory}: they set marl_drive's own env; "
            "pass your env's arguments as env.factory_kwargs.<name>=value"
        )


def loss_terms(algo: DictConfig | Any) -> list[str]:
    """The "loss*" terms the algorithm's TorchRL loss returns, which `loss.weights` may
    reweight: DQNLoss's `loss`; ClipPPOLoss's objective, critic and (with an entropy bonus)
    entropy; (discrete) SACLoss's actor, twin Q and temperature losses. tests/test_losses.py
    checks this list against the losses themselves."""
    name = algo.name
    if name == "dqn":
        return ["loss"]
    if name == "ppo":
        return ["loss_objective", "loss_critic"] + (["loss_entropy"] if algo.entropy_coeff > 0 else [])
    if name == "sac":
        return ["loss_actor", "loss_qvalue", "loss_alpha"]
    raise ConfigError(f"algo.name={name!r}; choose one of {list(ALGOS)}")


def check_loss(cfg: DictConfig) -> None:
    """`loss.weights` names terms of this algorithm's loss; `loss.extra_terms` entries are
    well formed and their targets import (before any simulation starts)."""
    valid = loss_terms(cfg.algo)
    unknown = sorted(set(cfg.loss.weights) - set(valid))
    if unknown:
        hint = (
            " (algo.entropy_coeff=0: no entropy bonus)"
            if cfg.algo.name == "ppo" and "loss_entropy" in unknown and cfg.algo.entropy_coeff <= 0
            else ""
        )
        raise ConfigError(
            f"loss.weights names unknown term(s) {unknown} for algo={cfg.algo.name}; valid: {valid}"
            f"{hint} (loss.extra_terms take their own weight)"
        )
    if not cfg.loss.extra_terms:
        return
    from ..losses.composition import TermConfig, resolve_target  # imports torchrl: only when needed

    fields = list(TermConfig.__dataclass_fields__)
    for i, entry in enumerate(cfg.loss.extra_terms):
        if not isinstance(entry, DictConfig):
            raise ConfigError(f"loss.extra_terms[{i}]={entry!r}: give a mapping {{target: pkg.mod.fn, weight: 0.1}}")
        unknown = sorted(set(entry) - set(fields))
        if unknown:
            raise ConfigError(f"loss.extra_terms[{i}] has unknown key(s) {unknown}; valid: {fields}")
        if "target" not in entry:
            raise ConfigError(f"loss.extra_terms[{i}] has no target (pkg.mod.fn); valid keys: {fields}")
        try:
            resolve_target(str(entry.target))
        except ValueError as exc:
            raise ConfigError(f"loss.extra_terms[{i}]: {exc}") from None


def to_dict(cfg: DictConfig) -> dict:
    return OmegaConf.to_container(cfg, resolve=True)


# -- help text from the schemas (`marl-drive train --help`, `eval --help`, `study scaling --help`)
def field_docs(schema) -> dict[str, str]:
    """A one-line description of each field of a dataclass schema: `field(metadata={"help": ...})`,
    else the comment on the field's lines with the comment-only lines continuing it (indented
    under it); a field a subclass redefines without a comment keeps its base class's."""
    docs: dict[str, str] = {}
    for klass in reversed(schema.__mro__):
        if dataclasses.is_dataclass(klass):
            docs.update(_field_comments(klass))
    for f in dataclasses.fields(schema):
        if f.metadata.get("help"):
            docs[f.name] = str(f.metadata["help"])
    return docs


def _field_comments(klass) -> dict[str, str]:
    try:
        source = textwrap.dedent(inspect.getsource(klass))
    except (OSError, TypeError):
        return {}
    comments = {
        tok.start[0]: tok.string
        for tok in tokenize.generate_tokens(io.StringIO(source).readline)
        if tok.type == tokenize.COMMENT
    }
    lines = source.splitlines()
    body = ast.parse(source).body[0].body
    fields = [n for n in body if isinstance(n, ast.AnnAssign) and isinstance(n.target, ast.Name)]
    out = {}
    for node in fields:
        parts = [comments[i].lstrip("#").strip() for i in range(node.lineno, node.end_lineno + 1) if i in comments]
        line = node.end_lineno + 1  # comment-only lines right after it, their text indented ("#    ..."), continue it
        while line in comments and lines[line - 1].strip() == comments[line] and comments[line].startswith("#  "):
            parts.append(comments[line].lstrip("#").strip())
            line += 1
        if parts:
            out[node.target.id] = " ".join(p for p in parts if p)
    return out


def format_value(value) -> str:
    """A value as it is written in a key=value override."""
    if isinstance(value, (DictConfig, ListConfig)):
        value = OmegaConf.to_container(value)
    if value is None:
        return "null"
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(format_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k}: {format_value(v)}" for k, v in value.items()) + "}"
    return str(value)


def schema_help(schema, values=None, prefix: str = "", skip=(), width: int = 40) -> list[str]:
    """`  prefix.key = default   description` for each field of `schema`; `values` (a config
    node or a mapping) gives the defaults to show, else the schema's own."""
    docs = field_docs(schema)
    out = []
    for f in dataclasses.fields(schema):
        if f.name in skip:
            continue
        if values is not None:
            value = values[f.name]
        elif f.default is not dataclasses.MISSING:
            value = f.default
        elif f.default_factory is not dataclasses.MISSING:
            value = f.default_factory()
        else:
            value = "???"
        head = f"  {prefix}{f.name} = {format_value(value)}"
        doc = docs.get(f.name, "")
        out.append(f"{head:<{width}} {doc}".rstrip() if len(head) < width else f"{head}\n{'':<{width}} {doc}".rstrip())
    return out

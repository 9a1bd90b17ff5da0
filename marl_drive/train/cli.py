"""`marl-drive train ...` and `marl-drive eval ...` (key=value arguments).

marl-drive train algo=ppo scenario=merge env.n_agents=4 collector.total_frames=200000
marl-drive eval checkpoint=runs/ppo-merge-.../checkpoints episodes=10
marl-drive eval policy=sumo scenario=merge env.n_agents=4 episodes=10 seeds=[0,1,2]
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass, fields
from pathlib import Path

from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from .config import DQN_DRAWS_NOTHING, ConfigError, compose, format_value, take_config_dirs


def train_from_config(cfg: DictConfig) -> dict:
    """Run the algorithm `cfg.algo.name` selects; returns its final metrics and run folder."""
    import importlib

    try:
        return importlib.import_module(f"marl_drive.train.{cfg.algo.name}").main(cfg)
    finally:  # a run that failed before its collector existed must not leave a Ray it started
        if "marl_drive.collectors.ray" in sys.modules:
            sys.modules["marl_drive.collectors.ray"].disconnect()


HELP_FLAGS = ("-h", "--help")

TRAIN_EXAMPLES = (
    "marl-drive train algo=ppo scenario=merge env.n_agents=4 collector.total_frames=200000",
    "marl-drive train algo=sac env.action=continuous logger=csv run_dir=runs/sac-merge",
    "marl-drive train algo=mappo scenario=roundabout env.n_agents=8 collector.workers=4 "
    "collector.frames_per_batch=4000",
    "marl-drive train algo=ppo 'loss.weights={loss_entropy: 2.0}' "
    "'loss.extra_terms=[{target: marl_drive.losses.examples.keep_lane_bc, weight: 0.1}]'",
    "marl-drive train algo=ppo scenario=merge env.n_agents=4 run_dir=runs/ppo-merge resume=runs/ppo-merge "
    "collector.total_frames=400000   (resume: the same overrides again, a larger budget)",
    "marl-drive train algo=dqn scenario=merge algo.lr=1e-3 --help   (the defaults under these overrides)",
)


def _preset_note(group: str, name: str) -> str:
    """What a preset file is: its leading comment, or a built-in scenario's description."""
    from .config import preset_file

    path = preset_file(group, name)
    lines = [line for line in path.read_text().splitlines() if not line.startswith("# @package")]
    settings = {k: v for k, v in OmegaConf.to_container(OmegaConf.load(path)).items() if k != "defaults"}
    if group == "scenario":
        from .. import scenarios

        if name in scenarios.names():
            note = scenarios.info(name).description
            # a preset of the whole config (`# @package _global_`) sets more than the scenario
            more = _flat(settings) if "scenario" in settings else {}
            more.pop("scenario.name", None)
            if more:
                note += "; training settings: " + ", ".join(f"{k}={format_value(v)}" for k, v in more.items())
            return note
    note = " ".join(line.lstrip("#").strip() for line in lines[:3] if line.startswith("#")).strip()
    if note:
        return note
    return ", ".join(f"{k}={format_value(v)}" for k, v in settings.items())


def _flat(tree: dict, prefix: str = "") -> dict:
    """{"a": {"b": 1}} -> {"a.b": 1}: the keys of a preset as a command line writes them."""
    out: dict = {}
    for key, value in tree.items():
        if isinstance(value, dict) and value:
            out.update(_flat(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def train_help(argv=(), algo: str | None = None) -> str:
    """`marl-drive train --help`: what it does, the preset groups, every key with its default
    (the composed config under `argv`, e.g. algo=sac) and description (from the schemas in
    train/config.py), examples."""
    import dataclasses

    from ..envs.config import EnvConfig as CoreEnvConfig
    from . import config as C

    chosen = algo or next((a.split("=", 1)[1] for a in argv if a.split("=", 1)[0] == "algo"), None)
    cfg = compose(argv, algo=algo)
    prog = "marl-drive train" if algo is None else f"python -m marl_drive.train.{algo}"
    out = [
        f"usage: {prog} [key=value ...]"
        + ("   (or: python -m marl_drive.train.{dqn,ppo,sac} [key=value ...])" if algo is None else ""),
        "",
        ("Train egos with DQN, PPO / MAPPO or SAC" if algo is None else f"Train egos with {algo.upper()}")
        + " on SUMO scenarios (TorchRL). Each argument is a Hydra override of",
        f"{C.CONFIG_DIR / 'train.yaml'}: GROUP=PRESET picks a preset file, KEY=VALUE sets one key. Every section is",
        "checked against its schema (marl_drive/train/config.py): an unknown key, a wrong type or a bad value is an",
        "error (exit 2) before any simulation starts. The run folder (run_dir) gets config.yaml, provenance.json,",
        "checkpoints/, csv/ and wandb/ (offline); progress goes to stderr.",
        "",
        f"Presets of your own: --config-dir DIR (or ${C.CONFIG_DIR_ENV}=DIR) adds DIR/GROUP/NAME.yaml files.",
        "",
        "config groups (GROUP=PRESET, a file in marl_drive/configs/GROUP/ or a config folder of yours):",
    ]
    defaults = C.default_presets()
    for group in ("algo", "scenario", "model", "logger") if algo is None else ("scenario", "model", "logger"):
        out.append(f"  {group}:")
        for name in sorted(C._options(group)):
            mark = " (default)" if defaults.get(group) == name else ""
            out.append(f"    {name + mark:<32} {_preset_note(group, name)}".rstrip())
    out.append("  algo_scenario (picked, not chosen: ALGO_SCENARIO where it exists; its keys can be overridden):")
    for name in sorted(C._options("algo_scenario")):
        out.append(f"    {name:<32} {_preset_note('algo_scenario', name)}".rstrip())
    algos = [chosen] if chosen else list(C.ALGOS)
    for name in algos:
        a = cfg.algo if chosen else compose([*argv, f"algo={name}"]).algo
        schema = {"dqn": C.DQNConfig, "ppo": C.PPOConfig, "sac": C.SACConfig}[a.name]
        out += ["", f"algo={name}: {_preset_note('algo', name)}"]
        out += C.schema_help(schema, a, prefix="algo.")
        out.append(f"  loss.weights may reweight: {', '.join(C.loss_terms(a))}")
    sections = [f for f in dataclasses.fields(C.TrainConfig) if dataclasses.is_dataclass(f.default_factory)]
    for f in sections:
        schema = f.default_factory
        doc = (schema.__doc__ or "").strip().splitlines()[0] if schema.__doc__ else ""
        out += ["", f"{f.name}: {doc}".rstrip()]
        out += C.schema_help(schema, cfg[f.name], prefix=f"{f.name}.")
        if f.name == "scenario":
            out += _scenario_params_help(str(cfg.scenario.name))
        if f.name == "env":
            own = {g.name for g in dataclasses.fields(C.EnvConfig)} | {"seed"}
            keys = [g.name for g in dataclasses.fields(CoreEnvConfig) if g.name not in own]
            out.append(f"  env.overrides keys: {', '.join(keys)}")
    out += ["", "top-level keys: the run as a whole"]
    out += C.schema_help(C.TrainConfig, cfg, skip={"algo", *(f.name for f in sections)})
    out += ["", "examples:"] + [f"  {e}" for e in TRAIN_EXAMPLES]
    return "\n".join(out)


def _scenario_params_help(name: str) -> list[str]:
    from .. import scenarios

    try:
        params = scenarios.scenario_params(name)
    except Exception:  # a custom path not there (yet): nothing to list
        return []
    shown = [f"{k}={format_value(v)}" if not isinstance(v, dict) else f"{k}={{...}}" for k, v in params.items()]
    return [f"  scenario.params of {name} (scenario.params.KEY=VALUE): {', '.join(shown)}"]


def train(argv=(), algo: str | None = None) -> int:
    """`marl-drive train key=value ...`; `algo` fixes the algorithm (the per-algorithm scripts)."""
    argv = [str(a) for a in argv]
    try:
        argv = take_config_dirs(argv)
        if any(a in HELP_FLAGS for a in argv):
            print(train_help([a for a in argv if a not in HELP_FLAGS], algo=algo))
            return 0
        cfg = compose(argv, algo=algo)
        result = train_from_config(cfg)
    except (ConfigError, FileNotFoundError) as exc:
        print(f"{'marl-drive train' if algo is None else 'marl_drive.train.' + algo}: error: {exc}", file=sys.stderr)
        return 2
    print(f"done: {result['counters'].frames} frames, run folder {result['run_dir']}")
    return 0


@dataclass
class EvalConfig:
    """`marl-drive eval` arguments (key=value)."""

    checkpoint: str | None = None  # a checkpoint file or a run folder (its latest checkpoint)
    policy: str | None = None  # or a baseline (random, keep_lane, sumo) or zoo agent name
    episodes: int = 5  # per seed
    seed: int | None = None  # default: the training seed + 10000 (checkpoints), 0 (policies)
    seeds: list[int] | None = None  # several seeds: `episodes` episodes each, pooled
    video: bool = True  # a GIF of the first episode, if the env can render
    record: bool = False  # write every episode to <run folder>/recordings (replay: marl-drive view FOLDER)
    out: str | None = None  # default: <run folder>/eval.json, runs/eval-<policy>-<scenario>/eval.json
    baselines: list[str] | None = None  # also these baselines / zoo agents, same scenario and episodes, in one table
    deterministic: bool = True  # the policy's most likely action; false: actions drawn from it (seeded per episode)
    env_args: tuple = ()  # policies: training-config overrides (scenario=..., env.n_agents=...); not a key


_EVAL_KEYS = tuple(f.name for f in fields(EvalConfig) if f.name != "env_args")  # the key=value keys


def _eval_config(argv) -> EvalConfig:
    items, env_args = {}, []
    for arg in argv:
        if "=" not in arg:
            raise ConfigError(f"argument {arg!r} is not key=value (e.g. checkpoint=PATH episodes=10)")
        key, value = arg.split("=", 1)
        if key in _EVAL_KEYS:
            items[key] = value
        else:
            env_args.append(arg)
    try:
        cfg = OmegaConf.merge(
            OmegaConf.structured(EvalConfig), OmegaConf.from_dotlist([f"{k}={v}" for k, v in items.items()])
        )
    except OmegaConfBaseException as exc:
        raise ConfigError(f"bad eval arguments: {str(exc).splitlines()[0]}") from None
    if (cfg.checkpoint is None) == (cfg.policy is None):
        raise ConfigError(
            "give checkpoint=PATH (a .pt file or a run folder) or policy=NAME (random, keep_lane, "
            "sumo or a zoo agent), one of them"
        )
    if cfg.checkpoint is not None and env_args:
        raise ConfigError(
            f"unknown eval argument(s) {env_args}: a checkpoint brings its own scenario and env; "
            f"valid: {list(_EVAL_KEYS)}"
        )
    if cfg.episodes < 1:
        raise ConfigError(f"episodes={cfg.episodes}: must be at least 1")
    if cfg.policy is not None and not cfg.deterministic:
        raise ConfigError(
            f"deterministic=false with policy={cfg.policy}: baselines and zoo agents choose their own actions; "
            "it applies to checkpoints (checkpoint=PATH)"
        )
    if cfg.seeds is not None and (len(cfg.seeds) == 0 or cfg.seed is not None):
        raise ConfigError(f"seeds={cfg.seeds}: give a non-empty list, and not together with seed=")
    if cfg.baselines is not None:
        from ..policies import POLICIES, is_known
        from ..zoo import names as zoo_names

        known = [*POLICIES, *zoo_names()]
        unknown = [b for b in cfg.baselines if not is_known(b)]
        if unknown:
            raise ConfigError(f"baselines={list(cfg.baselines)}: unknown {unknown}; choose from {known}")
    args = OmegaConf.to_object(cfg)
    args.env_args = tuple(env_args)
    return args


def _episode_seeds(seeds: list[int]) -> list[int]:
    """The first episode seed of each evaluation seed (episodes then count up from it)."""
    return [1000 * int(s) for s in seeds] if len(seeds) > 1 else [int(seeds[0])]


def evaluate_checkpoint(args: EvalConfig) -> dict:
    """Evaluate a checkpoint or a baseline policy; writes and returns the summary (eval.json)."""
    from . import common

    if args.policy is not None:
        cfg = compose(args.env_args)
        state = None
        scenario = Path(str(cfg.scenario.name)).stem
        run_dir = Path(args.out).parent if args.out else Path("runs") / f"eval-{args.policy}-{scenario}"
        default_seed = 0
    else:
        state = common.load_checkpoint(args.checkpoint)  # missing -> FileNotFoundError before any SUMO
        if not args.deterministic and state["algo"] == "dqn":
            raise ConfigError(
                f"deterministic=false with a DQN checkpoint: {DQN_DRAWS_NOTHING}; "
                "evaluate it with deterministic=true (the default)"
            )
        cfg = OmegaConf.create(state["config"])
        run_dir = Path(state["path"]).parent.parent
        default_seed = int(cfg.seed) + 10_000
    seeds = args.seeds or [args.seed if args.seed is not None else default_seed]
    run_dir.mkdir(parents=True, exist_ok=True)

    def episodes(
        policy_name: str | None, video_path: Path | None, record: bool = False
    ) -> tuple[list[dict], str | None]:
        env = common.spec_env(cfg)
        if record:
            from ..replay import record as start_recording

            start_recording(env.core, run_dir / "recordings")
        results, video = [], None
        try:
            if policy_name is not None:
                policy = common.baseline_policy(policy_name, env, seed=seeds[0])
            else:
                policy = common.eval_policy(state, env)
            for k, (seed, first) in enumerate(zip(seeds, _episode_seeds(seeds), strict=True)):
                got, note = common.run_episodes(
                    env,
                    policy,
                    args.episodes,
                    seed=first,
                    video_path=video_path if k == 0 else None,
                    deterministic=args.deterministic or policy_name is not None,  # the baselines beside it
                )
                video = video or note
                results += [{**r, "seed": int(seed), "episode_seed": first + r["episode"]} for r in got]
        finally:
            env.close()
        return results, video

    results, video = episodes(args.policy, run_dir / "eval_episode.gif" if args.video else None, record=args.record)
    if state is None:
        head = {
            "policy": args.policy,
            "scenario": str(cfg.scenario.name),
            "n_agents": int(cfg.env.n_agents),
            "action": str(cfg.env.action),
        }
    else:
        head = {
            "checkpoint": state["path"],
            "algo": state["algo"],
            "frames": state["counters"]["frames"],
            "scenario": str(cfg.scenario.name),
            "n_agents": int(cfg.env.n_agents),
            "deterministic": bool(args.deterministic),
        }
    summary = {
        **head,
        "seeds": [int(s) for s in seeds],
        **common.summarise(results),
        "results": results,
        "video": video,
    }
    if args.baselines:  # the same episodes (seeds) under each baseline, for the comparison table
        summary["baselines"] = {}
        for name in args.baselines:
            stats = common.summarise(episodes(name, None)[0])
            summary["baselines"][name] = {k: stats[k] for k in ("episodes", "overall", "ci95", "wilson95")}
    if args.record:
        summary["recordings"] = str(run_dir / "recordings")
    out = Path(args.out) if args.out else run_dir / "eval.json"
    out.write_text(json.dumps(summary, indent=2))
    summary["out"] = str(out)
    return summary


def _fmt(value, spec: str) -> str:
    return "-" if value is None else format(value, spec)


EVAL_EXAMPLES = (
    "marl-drive eval checkpoint=runs/ppo-merge-20250101-120000 episodes=10",
    "marl-drive eval checkpoint=runs/ppo-merge-20250101-120000/checkpoints/iter_000010.pt seeds=[0,1,2] video=false",
    "marl-drive eval policy=sumo scenario=merge env.n_agents=4 episodes=10 seeds=[0,1,2]",
    "marl-drive eval policy=keep_lane scenario=roundabout env.n_agents=2 out=results/keep_lane.json",
    "marl-drive eval checkpoint=runs/ppo-merge-20250101-120000 record=true   (then: marl-drive view "
    "runs/ppo-merge-20250101-120000/recordings)",
)


def eval_help() -> str:
    """`marl-drive eval --help`: what it does, its keys with defaults and descriptions, examples."""
    from ..policies import POLICIES
    from .config import schema_help

    return "\n".join(
        [
            "usage: marl-drive eval checkpoint=PATH [key=value ...]",
            "       marl-drive eval policy=NAME [key=value ...]",
            "                       [training overrides: scenario=... env.n_agents=... ...]",
            "",
            "Evaluate a trained checkpoint, or a baseline policy or zoo agent, on seeded episodes (a checkpoint's",
            "most likely action at each step; deterministic=false draws its actions): per ego and overall success,",
            "collision and off-road rates, mean speed, route progress and completion, return, with 95% bootstrap",
            "confidence intervals over episodes. Writes eval.json (and a GIF of the first episode); exit 2 on bad",
            "arguments, before any simulation starts.",
            "",
            "keys (EvalConfig in marl_drive/train/cli.py):",
            *schema_help(EvalConfig, skip={"env_args"}),
            "",
            "A checkpoint brings its own scenario and env. With policy=NAME every other key=value is a training-",
            "config override choosing them (scenario=merge env.n_agents=4 env.action=continuous ...; see",
            "marl-drive train --help).",
            f"policies: {', '.join(POLICIES)}, or a zoo agent name (marl-drive zoo list)",
            "",
            "examples:",
            *(f"  {e}" for e in EVAL_EXAMPLES),
        ]
    )


def evaluate(argv=()) -> int:
    argv = [str(a) for a in argv]
    if any(a in HELP_FLAGS for a in argv):
        print(eval_help())
        return 0
    try:
        argv = take_config_dirs(argv)
        args = _eval_config(argv)
        summary = evaluate_checkpoint(args)
    except (ConfigError, FileNotFoundError, ValueError) as exc:
        print(f"marl-drive eval: error: {exc}", file=sys.stderr)
        return 2
    if "policy" in summary:
        what = f"policy {summary['policy']}"
    else:
        what = f"{summary['algo']} checkpoint {summary['checkpoint']} ({summary['frames']} frames)"
        if not summary["deterministic"]:
            what += ", actions drawn from the policy"
    print(
        f"{what} on {summary['scenario']} with {summary['n_agents']} egos: {summary['episodes']} episodes, "
        f"seeds {summary['seeds']}"
    )
    print(
        f"{'agent':>8} {'success':>8} {'collision':>9} {'off_road':>8} {'speed m/s':>9} {'progress m':>10} "
        f"{'completion':>10} {'return':>8}"
    )
    for name, row in [*summary["per_agent"].items(), ("all", summary["overall"])]:
        print(
            f"{name:>8} {_fmt(row['success'], '>8.2f')} {_fmt(row['collision'], '>9.2f')} "
            f"{_fmt(row['off_road'], '>8.2f')} {_fmt(row['mean_speed'], '>9.2f')} "
            f"{_fmt(row['route_progress'], '>10.1f')} {_fmt(row['route_completion'], '>10.2f')} "
            f"{_fmt(row['return'], '>8.2f')}"
        )
    print(f"95% confidence intervals ({summary['ci_method']}):")
    for key, value in summary["overall"].items():
        lo_hi = summary["ci95"][key]
        ci = "-" if lo_hi is None else f"[{lo_hi[0]:.3f}, {lo_hi[1]:.3f}]"
        wilson = summary["wilson95"].get(key)
        extra = f"  Wilson over ego-episodes [{wilson[0]:.3f}, {wilson[1]:.3f}]" if wilson else ""
        print(f"  {key:>16} {_fmt(value, '.3f'):>9} {ci}{extra}")
    if "social" in summary:
        print(
            "social vehicles (bubbles, social agents; not egos), totals: "
            + ", ".join(f"{k} {v}" for k, v in summary["social"].items())
        )
    if "baselines" in summary:
        print_comparison(summary)
    print(summary["video"] or "no video requested")
    if "recordings" in summary:
        print(f"recorded episodes: {summary['recordings']} (replay: marl-drive view {summary['recordings']})")
    print(f"written: {summary['out']}")
    return 0


def print_comparison(summary: dict) -> None:
    """The evaluated policy beside each baseline on the same episodes: success and collision
    with their 95 % Wilson intervals over ego-episodes, off-road, mean speed, return."""
    name = summary.get("policy") or f"{summary['algo']} (trained)"
    rows = [(name, summary), *summary["baselines"].items()]
    print(f"\ncompared on the same {summary['episodes']} episodes (95% Wilson intervals over ego-episodes):")
    print(f"{'policy':<18} {'success':>20} {'collision':>20} {'off_road':>8} {'speed m/s':>9} {'return':>8}")

    def rate(row: dict, key: str) -> str:
        lo_hi = row["wilson95"].get(key)
        ci = f" [{lo_hi[0]:.2f}, {lo_hi[1]:.2f}]" if lo_hi else ""
        return f"{_fmt(row['overall'][key], '.2f')}{ci}"

    for label, row in rows:
        o = row["overall"]
        print(
            f"{label:<18} {rate(row, 'success'):>20} {rate(row, 'collision'):>20} {_fmt(o['off_road'], '>8.2f')} "
            f"{_fmt(o['mean_speed'], '>9.2f')} {_fmt(o['return'], '>8.2f')}"
        )

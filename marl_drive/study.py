"""`marl-drive study scaling`: how cost and learning change with the number of egos.

    marl-drive study scaling name=scaling n_agents=[1,2,4,8,16,32] share_params=[true,false] \\
        seeds=[0,1,2] algo=[ppo,mappo] scenario=intersection frames=50000 parallel=2

Each cell (algorithm x N egos x shared / per-ego parameters x seed) runs in its own
subprocess (one SUMO per process; a crash loses only that cell) and writes
study/<name>/cells/<cell>.json: env agent-steps/s (random actions, no learning), training
frames/s and agent-steps/s, peak RSS, wall time, the training episode metrics per iteration
(the learning curve) and evaluations of up to `eval_points` checkpoints along the run (the
last one included), each at its frames, agent-steps and wall time. A cell whose JSON exists
is done: a rerun skips it (resume); a cell without one (failed, timed out, interrupted)
starts again from an empty run folder. At the end study/<name>/report.md gathers the cells
into tables and PNG plots, with results.csv.
"""

from __future__ import annotations

import csv
import json
import os
import resource
import shutil
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from omegaconf import ListConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from .train.config import DQN_DRAWS_NOTHING, ConfigError


@dataclass
class ScalingConfig:
    """`marl-drive study scaling` arguments (key=value)."""

    name: str = "scaling"  # the study's folder: <root>/<name>
    n_agents: list = field(default_factory=lambda: [1, 2, 4, 8, 16])  # ego counts N, one cell row each
    share_params: list = field(default_factory=lambda: [True, False])  # shared and / or per-ego networks
    seeds: list = field(default_factory=lambda: [0, 1, 2])  # a cell per seed
    algo: Any = "ppo"  # dqn, ppo, mappo or sac, or a list of them: [ppo,mappo] compares IPPO with MAPPO
    scenario: str = "merge"  # a scenario preset (marl_drive/configs/scenario, or a --config-dir of yours)
    frames: int = 20_000  # training frames per cell (a frame: one step of one scene, N agent-steps)
    num_envs: int = 8  # scenes in the cell's simulation (env.num_envs)
    respawn: bool = True  # training: a finished ego is replaced at once, so N egos are live at every step
    env_steps: int = 300  # env steps of the random-action throughput measurement
    eval_episodes: int = 20  # deterministic episodes per evaluated checkpoint (one mission per ego)
    eval_points: int = 4  # checkpoints evaluated per cell at most, evenly spread (the last included)
    late_points: int = 3  # the report's "late success": each cell's mean over its last this many checkpoints
    eval_deterministic: bool = True  # evaluate the policy's most likely actions; false: actions drawn from it
    thresholds: list = field(default_factory=lambda: [0.7, 0.9])  # fractions of the best group's final
    #                   success: the report gives the wall time and agent-steps each cell took to reach them
    parallel: int = 1  # cells run at once, each in its own process (their throughputs then share the CPUs)
    baselines: list = field(default_factory=list)  # zoo drivers (random, keep_lane, sumo) evaluated at
    #                   every N on the cells' evaluation episodes: how hard the task is at that N
    root: str = "study"  # where study folders go
    train_args: list = field(default_factory=list)  # more training overrides, e.g. ["model=small"]
    timeout_s: float = 0.0  # per cell; 0 = none


def parse(argv) -> ScalingConfig:
    """The study's `key=value` arguments, validated (a ConfigError says what is wrong)."""
    items = []
    for arg in argv:
        if "=" not in arg:
            raise ConfigError(f"argument {arg!r} is not key=value (e.g. n_agents=[1,2,4] frames=20000)")
        items.append(arg)
    try:
        cfg = OmegaConf.merge(OmegaConf.structured(ScalingConfig), OmegaConf.from_dotlist(items))
    except OmegaConfBaseException as exc:
        raise ConfigError(f"bad study arguments: {str(exc).splitlines()[0]}") from None
    out = OmegaConf.to_object(cfg)
    if not out.n_agents or any(int(n) < 1 for n in out.n_agents):
        raise ConfigError(f"n_agents={out.n_agents}: give a non-empty list of positive counts")
    if not out.seeds or not out.share_params or out.frames < 1:
        raise ConfigError("seeds and share_params must be non-empty lists and frames at least 1")
    if out.eval_points < 1 or out.eval_episodes < 1 or out.late_points < 1:
        raise ConfigError(
            f"eval_points={out.eval_points}, eval_episodes={out.eval_episodes}, late_points={out.late_points}: "
            "each must be at least 1"
        )
    names = algos(out)
    unknown = [a for a in names if a not in ALGOS]
    if not names or unknown or len(set(names)) < len(names):
        raise ConfigError(f"algo={out.algo}: give one of {', '.join(ALGOS)} or a list of them, each once")
    if not out.eval_deterministic and "dqn" in names:
        raise ConfigError(
            f"eval_deterministic=false with algo dqn: {DQN_DRAWS_NOTHING}; leave eval_deterministic=true or drop dqn"
        )
    if out.num_envs < 1 or out.parallel < 1:
        raise ConfigError(f"num_envs={out.num_envs}, parallel={out.parallel}: both must be at least 1")
    from .policies import is_known

    unknown = [b for b in out.baselines if not is_known(str(b))]
    if unknown:
        raise ConfigError(f"baselines={out.baselines}: {unknown} unknown; e.g. baselines=[sumo,keep_lane,random]")
    if not all(0 < float(q) <= 1 for q in out.thresholds):
        raise ConfigError(f"thresholds={out.thresholds}: fractions of the best final success, in (0, 1]")
    return out


ALGOS = ("dqn", "ppo", "mappo", "sac")
ALGO_LABELS = {"ppo": "IPPO", "mappo": "MAPPO", "dqn": "DQN", "sac": "SAC"}


def algos(cfg: ScalingConfig) -> list[str]:
    """The study's algorithms: `algo` as a list."""
    return [str(a) for a in cfg.algo] if isinstance(cfg.algo, (list, tuple, ListConfig)) else [str(cfg.algo)]


def cell_name(algo: str, n: int, shared: bool, seed: int) -> str:
    return f"{algo}-n{n:02d}-{'shared' if shared else 'independent'}-s{seed}"


def cells(cfg: ScalingConfig) -> list[dict]:
    """Every cell of the grid, algorithm x N x parameters x seed, in the order the sweep runs
    them: seed by seed, so that an interrupted sweep has whole grids of its first seeds."""
    return [
        {
            "algo": a,
            "n_agents": int(n),
            "share_params": bool(s),
            "seed": int(seed),
            "name": cell_name(a, int(n), bool(s), int(seed)),
        }
        for seed in cfg.seeds
        for a in algos(cfg)
        for n in cfg.n_agents
        for s in cfg.share_params
    ]


def checkpoint_every(iterations: int, eval_points: int) -> int:
    """Iterations between the checkpoints a cell evaluates: they fall at every multiple of it
    and at the last iteration, at most `eval_points` of them (ceil(iterations / every) <=
    eval_points), and as many as equal spacing allows."""
    return -(-iterations // eval_points)


def eval_seed(cfg: ScalingConfig, seed: int) -> int:
    """The first evaluation episode's seed of the cells trained with `seed`: each training
    seed evaluates on `eval_episodes` episodes of its own (no two seeds share one), far
    from the training seeds."""
    return 10_000 + seed * cfg.eval_episodes


def baseline_cells(cfg: ScalingConfig) -> list[dict]:
    """A cell per (baseline, N): the baseline drives the N egos on the evaluation episodes of
    every training seed."""
    return [
        {"kind": "baseline", "baseline": str(b), "n_agents": int(n), "name": f"baseline-{b}-n{int(n):02d}"}
        for b in cfg.baselines
        for n in cfg.n_agents
    ]


def frames_per_batch(frames: int, scenes: int) -> int:
    """Frames per training iteration: about frames / 4, at least 16 and at most 1000 (a few
    iterations even on tiny budgets), a multiple of `scenes` (whole steps of every scene)
    and, where one such value is close, a divisor of `frames`, so that the run trains
    exactly its budget; otherwise the last batch runs past it (the cell records its frames)."""
    target = max(16, min(1000, frames // 4))
    target = max(scenes, target - target % scenes)
    for fpb in range(target, max(scenes, target // 2) - 1, -scenes):
        if frames % fpb == 0:
            return fpb
    return target


def _has_factory(cfg: ScalingConfig) -> bool:
    return any(str(a).replace("+", "").startswith("env.factory=") for a in cfg.train_args)


def training_overrides(cfg: ScalingConfig, cell: dict, run_dir: Path) -> list[str]:
    """The training overrides of one cell: its algorithm, N, parameters and seed, the scenes
    and respawn, the frame budget, checkpoints for `eval_points`, collection in the cell's
    process, then `train_args`."""
    fpb = frames_per_batch(cfg.frames, int(cfg.num_envs))
    iterations = -(-cfg.frames // fpb)
    every = checkpoint_every(iterations, cfg.eval_points)
    # a user's PettingZoo env (env.factory) brings its own agents: no scenes, no respawn
    respawn = f"env.overrides.respawn={str(bool(cfg.respawn)).lower()}"
    scenes = [] if _has_factory(cfg) else [f"env.num_envs={cfg.num_envs}", respawn]
    return [
        f"algo={cell['algo']}",
        f"scenario={cfg.scenario}",
        f"env.n_agents={cell['n_agents']}",
        *scenes,
        f"model.share_params={str(cell['share_params']).lower()}",
        f"seed={cell['seed']}",
        f"collector.total_frames={cfg.frames}",
        f"collector.frames_per_batch={fpb}",
        "logger=csv",
        f"run_dir={run_dir}",
        f"checkpoint_every={every}",
        "keep_checkpoints=1000",
        # collection in the cell's own process, so that its peak RSS and CPU cover all of
        # it; a crash loses only the cell, which runs in a subprocess of its own
        "collector.isolate=false",
        *cfg.train_args,
    ]


# evaluation episodes are those of `marl-drive eval`: one mission per ego, no respawn
EVAL_OVERRIDES = ("env.overrides.respawn=false",)


# -- one cell, in its own process --------------------------------------------------------------
def run_cell(spec: dict) -> dict:
    """Measure one cell (called in the cell's subprocess); returns its result."""
    import numpy as np
    import torch

    from .train import common
    from .train.config import compose

    run_dir = Path(spec["run_dir"])
    cfg = compose(spec["overrides"])
    t0 = time.perf_counter()
    # env throughput: random actions, no learning; agent-steps count every ego slot of every scene
    env = common.env_factory(cfg)()
    try:
        env.set_seed(int(cfg.seed))
        td = env.reset()
        slots = int(td.get(("agents", "mask")).numel())
        steps, start = 0, time.perf_counter()
        while steps < spec["env_steps"]:
            _, td = env.step_and_maybe_reset(env.rand_action(td))
            steps += 1
        env_sps = steps * slots / (time.perf_counter() - start)
    finally:
        env.close()
    # training
    from .train.cli import train_from_config

    start, started = time.perf_counter(), time.time()
    result = train_from_config(cfg)
    train_wall = time.perf_counter() - start
    frames = result["counters"].frames
    n = int(cfg.env.n_agents)
    # evaluation of the checkpoints: the learning outcome by frames and by wall time (a
    # checkpoint's file time since training began), the last one as the final. Evaluation
    # episodes are those of `marl-drive eval`: one mission per ego, no respawn
    eval_cfg = compose([*spec["overrides"], *EVAL_OVERRIDES])
    env = common.spec_env(eval_cfg)
    eval_curve = []
    try:
        for path in sorted((run_dir / "checkpoints").glob("iter_*.pt")):
            state = common.load_checkpoint(path)
            episodes, _ = common.run_episodes(
                env,
                common.eval_policy(state, env),
                spec["eval_episodes"],
                seed=spec["eval_seed"],
                deterministic=spec.get("eval_deterministic", True),
            )
            summary = common.summarise(episodes)
            at = int(state["counters"]["frames"])
            eval_curve.append(
                {
                    "frames": at,
                    "agent_steps": at * n,
                    "wall_s": path.stat().st_mtime - started,
                    **summary["overall"],
                    "ci95_success": summary["ci95"]["success"],
                }
            )
    finally:
        env.close()
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB -> MiB (Linux)
    return {
        **{k: spec[k] for k in ("name", "algo", "n_agents", "share_params", "seed")},
        "env_agent_steps_per_s": env_sps,
        "train_frames": frames,
        "train_frames_per_s": frames / train_wall,
        "train_agent_steps_per_s": frames * n / train_wall,
        "us_per_agent_step_train": 1e6 * train_wall / max(frames * n, 1),
        "us_per_agent_step_env": 1e6 / env_sps,
        "peak_rss_mb": rss,
        "wall_s": time.perf_counter() - t0,
        "train_wall_s": train_wall,
        "curve": read_curve(run_dir),
        "eval_curve": eval_curve,
        "eval": {
            "episodes": summary["episodes"],
            "seeds": [spec["eval_seed"] + k for k in range(spec["eval_episodes"])],
            **summary["overall"],
            "ci95": summary["ci95"],
        },
        "respawn": bool(cfg.env.overrides.get("respawn", False)),
        "num_envs": int(cfg.env.num_envs),
        "eval_deterministic": bool(spec.get("eval_deterministic", True)),
        "torch_threads": torch.get_num_threads(),
        "numpy": np.__version__,
    }


def read_curve(run_dir: Path) -> list[dict]:
    """The training metrics per iteration from the run's CSV logger, keyed by frames."""
    scalars = run_dir / "csv" / "scalars"
    rows: dict[int, dict] = {}
    for key in ("episode_return", "rate_reached_goal", "rate_collision", "rate_off_road", "fps"):
        path = scalars / f"{key}.csv"
        if not path.is_file():
            continue
        for line in path.read_text().splitlines():
            parts = line.split(",")
            try:
                step, value = int(float(parts[0])), float(parts[1])
            except (ValueError, IndexError):
                continue  # a header
            rows.setdefault(step, {"frames": step})[key] = value
    return [rows[k] for k in sorted(rows)]


def run_baseline(spec: dict) -> dict:
    """Evaluate one baseline at one N (called in the cell's subprocess) on the evaluation
    episodes of every training seed, as the trained cells are evaluated."""
    from .train import common
    from .train.config import compose

    cfg = compose([*spec["overrides"], *EVAL_OVERRIDES])
    env = common.spec_env(cfg)
    episodes = []
    try:
        for first in spec["eval_seeds"]:
            policy = common.baseline_policy(spec["baseline"], env, seed=first)
            got, _ = common.run_episodes(env, policy, spec["eval_episodes"], seed=first)
            episodes += got
    finally:
        env.close()
    summary = common.summarise(episodes)
    return {
        **{k: spec[k] for k in ("name", "kind", "baseline", "n_agents")},
        "eval": {
            "episodes": summary["episodes"],
            "seeds": [first + k for first in spec["eval_seeds"] for k in range(spec["eval_episodes"])],
            **summary["overall"],
            "ci95": summary["ci95"],
        },
    }


def _cell_main(spec_path: str) -> int:
    spec = json.loads(Path(spec_path).read_text())
    result = run_baseline(spec) if spec.get("kind") == "baseline" else run_cell(spec)
    out = Path(spec["out"])
    tmp = out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(result, indent=2))
    os.replace(tmp, out)  # the cell is done only once its whole result is there
    return 0


# -- the sweep ------------------------------------------------------------------------------------
def sweep(cfg: ScalingConfig, log=print) -> dict:
    """Run every cell not done yet (one subprocess each, `parallel` at once), then write the
    report."""
    from concurrent.futures import ThreadPoolExecutor

    from .train.config import compose

    root = Path(cfg.root) / cfg.name
    todo = cells(cfg) + baseline_cells(cfg)
    for algo in algos(cfg):  # bad training settings fail here, not in every cell
        cell = next(c for c in todo if c["algo"] == algo)
        compose(training_overrides(cfg, cell, root / "runs" / cell["name"]))
    (root / "cells").mkdir(parents=True, exist_ok=True)
    (root / "study.yaml").write_text(OmegaConf.to_yaml(OmegaConf.structured(cfg)))
    ran, skipped, failed, spent = [], [], [], []
    pending = []
    for k, cell in enumerate(todo, 1):
        if result_path(root, cfg, cell).is_file():
            skipped.append(cell["name"])
            log(f"[{k}/{len(todo)}] {cell['name']}: done before, skipped")
        else:
            pending.append((k, cell))
    lock = threading.Lock()
    left = [len(pending)]

    def run_one(k: int, cell: dict) -> None:
        out = root / "cells" / f"{cell['name']}.json"
        baseline = cell.get("kind") == "baseline"
        with lock:
            eta = f", ETA {sum(spent) / len(spent) * left[0] / cfg.parallel / 60:.1f} min" if spent else ""
            what = (
                f"evaluating {cell['baseline']} on {cfg.scenario}"
                if baseline
                else f"training {cfg.frames} frames of {cell['algo']} on {cfg.scenario}"
            )
            log(f"[{k}/{len(todo)}] {cell['name']}: {what}{eta}")
        run_dir = root / "runs" / cell["name"]
        if run_dir.exists():  # what a failed or interrupted attempt left: the cell starts clean
            shutil.rmtree(run_dir)
        if baseline:  # the env of the cells with this N, evaluated as they are
            like = {"algo": algos(cfg)[0], "n_agents": cell["n_agents"], "share_params": True, "seed": cfg.seeds[0]}
            spec = {
                **cell,
                "out": str(out),
                "eval_episodes": cfg.eval_episodes,
                "eval_seeds": [eval_seed(cfg, int(s)) for s in cfg.seeds],
                "overrides": training_overrides(cfg, like, run_dir),
            }
        else:
            spec = {
                **cell,
                "run_dir": str(run_dir),
                "out": str(out),
                "env_steps": cfg.env_steps,
                "eval_episodes": cfg.eval_episodes,
                "eval_seed": eval_seed(cfg, cell["seed"]),
                "eval_deterministic": cfg.eval_deterministic,
                "overrides": training_overrides(cfg, cell, run_dir),
            }
        spec_path = root / "cells" / f"{cell['name']}.spec.json"
        spec_path.write_text(json.dumps(spec, indent=2))
        start = time.perf_counter()
        try:
            proc = subprocess.run(
                [sys.executable, "-m", "marl_drive.study", str(spec_path)],
                timeout=cfg.timeout_s or None,
                capture_output=True,
                text=True,
            )
            code, err = proc.returncode, proc.stderr
        except subprocess.TimeoutExpired:
            code, err = -1, f"timed out after {cfg.timeout_s} s"
        with lock:
            spent.append(time.perf_counter() - start)
            left[0] -= 1
            if code == 0 and out.is_file():
                ran.append(cell["name"])
                (root / "cells" / f"{cell['name']}.error.txt").unlink(missing_ok=True)
                r = json.loads(out.read_text())
                if baseline:
                    log(
                        f"    {cell['name']}: {r['eval']['episodes']} episodes, success {r['eval']['success']:.2f}, "
                        f"collision {r['eval']['collision']:.2f}"
                    )
                else:
                    log(
                        f"    {cell['name']}: {r['train_frames']} frames in {r['train_wall_s']:.1f} s "
                        f"({r['train_frames_per_s']:.0f} frames/s), env {r['env_agent_steps_per_s']:.0f} "
                        f"agent-steps/s, eval success {r['eval']['success']:.2f}"
                    )
            else:
                failed.append(cell["name"])
                (root / "cells" / f"{cell['name']}.error.txt").write_text(err or f"exit code {code}")
                log(
                    f"    {cell['name']} FAILED (exit {code}): {(err or '').strip().splitlines()[-1:] or ''}; "
                    f"see {root / 'cells' / (cell['name'] + '.error.txt')}"
                )

    if cfg.parallel == 1:
        for k, cell in pending:
            run_one(k, cell)
    else:
        pool = ThreadPoolExecutor(max_workers=cfg.parallel)
        try:
            for future in [pool.submit(run_one, k, cell) for k, cell in pending]:
                future.result()
        except BaseException:  # Ctrl-C: no queued cell starts; the running ones get the signal too
            pool.shutdown(wait=True, cancel_futures=True)
            raise
        pool.shutdown()
    report = write_report(cfg, root)
    log(f"report: {report}")
    return {"ran": ran, "skipped": skipped, "failed": failed, "report": str(report)}


# -- the report -------------------------------------------------------------------------------------
def result_path(root: Path, cfg: ScalingConfig, cell: dict) -> Path:
    """Where a cell's result is: cells/<cell>.json. A study made before the algorithm was part
    of the grid named its cells without it (n04-shared-s0): such a result counts as the cell
    of the algorithm its spec trained (`algo=` in cells/<old name>.spec.json), so that its
    sweep resumes and its report can be written again."""
    path = root / "cells" / f"{cell['name']}.json"
    if not path.is_file() and "algo" in cell:  # training cells only; baseline cells have no legacy name
        legacy = root / "cells" / f"{cell['name'].split('-', 1)[1]}.json"
        spec = legacy.with_suffix(".spec.json")
        trained = json.loads(spec.read_text()).get("overrides", []) if spec.is_file() else []
        if legacy.is_file() and f"algo={cell['algo']}" in trained:
            return legacy
    return path


def load_results(root: Path, cfg: ScalingConfig) -> list[dict]:
    """The results of the grid's cells done in `root` (a result without `algo`, from a study
    made before the algorithm was part of the grid, gets the cell's)."""
    out = []
    for cell in cells(cfg):
        path = result_path(root, cfg, cell)
        if path.is_file():
            r = json.loads(path.read_text())
            r.setdefault("algo", cell["algo"])
            if "eval_deterministic" not in r:  # a result from before the key: its spec says, if it has it
                spec = path.with_suffix(".spec.json")
                r["eval_deterministic"] = (
                    json.loads(spec.read_text()).get("eval_deterministic", True) if spec.is_file() else True
                )
            out.append(r)
    return out


def load_baselines(root: Path, cfg: ScalingConfig) -> list[dict]:
    """The baseline cells done in `root`, of the baselines and N given."""
    paths = [root / "cells" / f"{c['name']}.json" for c in baseline_cells(cfg)]
    return [json.loads(p.read_text()) for p in paths if p.is_file()]


STATS = {  # report column -> a cell's value
    "env_agent_steps_per_s": lambda r: r["env_agent_steps_per_s"],
    "train_frames_per_s": lambda r: r["train_frames_per_s"],
    "train_agent_steps_per_s": lambda r: r.get("train_agent_steps_per_s", r["train_frames_per_s"] * r["n_agents"]),
    "us_per_agent_step_train": lambda r: r["us_per_agent_step_train"],
    "peak_rss_mb": lambda r: r["peak_rss_mb"],
    "wall_s": lambda r: r["wall_s"],
    "success": lambda r: r["eval"]["success"],
    "collision": lambda r: r["eval"]["collision"],
    "off_road": lambda r: r["eval"]["off_road"],
    "return": lambda r: r["eval"]["return"],
    # how much the last evaluation moved from the one before: near 0 where the curve has flattened
    "last_step": lambda r: (
        r["eval_curve"][-1]["success"] - r["eval_curve"][-2]["success"] if len(r.get("eval_curve", [])) > 1 else None
    ),
}


def late_success(r: dict, points: int) -> float | None:
    """A cell's mean evaluated success over its last `points` checkpoints (fewer if it has
    fewer): less at the mercy of one checkpoint than the final value where curves swing."""
    curve = r.get("eval_curve", [])[-points:]
    return sum(c["success"] for c in curve) / len(curve) if curve else None


def _group(results: list[dict], late_points: int = 3) -> dict:
    """(algo, N, shared) -> {"seeds": count, column: (mean, std, 95 % t half-width)} over
    the group's cells (one per seed); std and half-width are 0.0 and None for one cell.
    The columns are STATS's and "late_success" (`late_success` over `late_points`)."""
    import numpy as np

    from .eval.stats import t_half_width

    groups: dict[tuple, list] = {}
    for r in results:
        groups.setdefault((r.get("algo", "ppo"), r["n_agents"], r["share_params"]), []).append(r)
    columns = {**STATS, "late_success": lambda r: late_success(r, late_points)}
    table = {}
    for key, rows in sorted(groups.items(), key=lambda kv: (_order(kv[0][0]), kv[0][1], not kv[0][2])):
        stats: dict = {}
        for name, f in columns.items():
            values = np.array([v for v in (f(r) for r in rows) if v is not None], float)
            if not len(values):
                stats[name] = (None, None, None)
                continue
            std = float(values.std(ddof=1)) if len(values) > 1 else 0.0
            stats[name] = (float(values.mean()), std, t_half_width(values))
        table[key] = {"seeds": len(rows), **stats}
    return table


def reach(results: list[dict], table: dict, fractions) -> dict:
    """Per group and fraction q of the best group's final mean success: how many of its
    cells reached q x best at an evaluated checkpoint, and the mean wall time (training,
    seconds) and agent-steps at the first one that did, over the cells that reached it."""
    import numpy as np

    finals = [row["success"][0] for row in table.values() if row["success"][0] is not None]
    best = max(finals) if finals else 0.0
    out: dict = {}
    if best <= 0:  # nothing learned anywhere: no level to reach
        return {"best": best, "groups": {key: {} for key in table}}
    for key in table:
        rows = [r for r in results if (r.get("algo", "ppo"), r["n_agents"], r["share_params"]) == key]
        out[key] = {}
        for q in fractions:
            level = float(q) * best
            hits = [next((c for c in r.get("eval_curve", []) if c["success"] >= level - 1e-9), None) for r in rows]
            hits = [h for h in hits if h is not None]
            walls = [h["wall_s"] for h in hits if h.get("wall_s") is not None]
            steps = [h.get("agent_steps", h["frames"] * key[1]) for h in hits]
            out[key][float(q)] = {
                "level": level,
                "reached": len(hits),
                "cells": len(rows),
                "wall_s": float(np.mean(walls)) if walls else None,
                "agent_steps": float(np.mean(steps)) if steps else None,
            }
    return {"best": best, "groups": out}


def _points(results: list[dict]) -> str:
    """How many checkpoints the cells evaluated: "3", or "2 to 3" where cells differ."""
    counts = sorted({len(r.get("eval_curve", [])) for r in results})
    if not counts:
        return "0"
    return str(counts[0]) if len(counts) == 1 else f"{counts[0]} to {counts[-1]}"


def _order(algo: str) -> tuple:
    """Algorithms in ALGOS order (IPPO before MAPPO), then others by name."""
    return (ALGOS.index(algo) if algo in ALGOS else len(ALGOS), algo)


def _label(algo: str, shared: bool) -> str:
    return f"{ALGO_LABELS.get(algo, algo)}, {'shared' if shared else 'independent'}"


def _fmt(stat: tuple, digits: int) -> str:
    """mean ± 95 % half-width (mean alone for one seed)."""
    mean, _, half = stat
    if mean is None:
        return "-"
    return f"{mean:.{digits}f}" + (f" ± {half:.{digits}f}" if half is not None else "")


CSV_KEYS = [
    "name",
    "algo",
    "n_agents",
    "share_params",
    "seed",
    "env_agent_steps_per_s",
    "train_frames",
    "train_frames_per_s",
    "train_agent_steps_per_s",
    "us_per_agent_step_train",
    "us_per_agent_step_env",
    "peak_rss_mb",
    "wall_s",
]
CURVE_KEYS = ["frames", "agent_steps", "wall_s", "success", "collision", "off_road", "route_completion", "return"]


def write_report(cfg: ScalingConfig, root: Path) -> Path:
    """report.md, results.csv, eval_curves.csv, results.json and the PNG plots of the cells
    done in `root`; returns the report's path. A `findings.md` in `root` (what the data say,
    written by whoever ran the study) opens the report."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    results = load_results(root, cfg)
    baselines = load_baselines(root, cfg)
    table = _group(results, cfg.late_points)
    reached = reach(results, table, cfg.thresholds)
    with open(root / "results.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(CSV_KEYS + ["success", "collision", "off_road", "return", "late_success", "eval_deterministic"])
        for r in results:
            w.writerow(
                [STATS[k](r) if k in STATS else r.get(k) for k in CSV_KEYS]
                + [r["eval"][k] for k in ("success", "collision", "off_road", "return")]
                + [late_success(r, cfg.late_points), r.get("eval_deterministic", True)]
            )
    with open(root / "eval_curves.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["name", "algo", "n_agents", "share_params", "seed", *CURVE_KEYS])
        for r in results:
            for c in r.get("eval_curve", []):
                w.writerow(
                    [r["name"], r["algo"], r["n_agents"], r["share_params"], r["seed"]]
                    + [c.get(k, c["frames"] * r["n_agents"] if k == "agent_steps" else None) for k in CURVE_KEYS]
                )
    (root / "results.json").write_text(json.dumps(results, indent=2))

    plots = {}
    modes = sorted({(a, s) for a, _, s in table}, key=lambda m: (_order(m[0]), not m[1]))
    if results:  # nothing to plot before the first cell is done

        def line_plot(file, metric, ylabel, title, values=None, notes=None, reference=None, ylim=None):
            fig, ax = plt.subplots(figsize=(5.5, 3.8))
            for name in dict.fromkeys(b["baseline"] for b in baselines) if reference else ():
                pts = sorted((b["n_agents"], b["eval"][reference]) for b in baselines if b["baseline"] == name)
                ax.plot(*zip(*pts, strict=True), linestyle="--", color="grey", alpha=0.8, marker="x")
                ax.annotate(name, pts[-1], fontsize=7, xytext=(3, -8), textcoords="offset points", color="grey")
            for a, s in modes:
                ns = sorted(n for aa, n, ss in table if (aa, ss) == (a, s))
                if values is None:
                    stats = [table[(a, n, s)][metric] for n in ns]
                    mean = [st[0] for st in stats]
                    err = [st[2] or 0.0 for st in stats]
                else:
                    mean, err = [values((a, n, s)) for n in ns], None
                pts = [(n, m, e) for n, m, e in zip(ns, mean, err or [0.0] * len(ns), strict=True) if m is not None]
                if pts:
                    x, y, e = zip(*pts, strict=True)
                    ax.errorbar(x, y, yerr=e if err else None, marker="o", capsize=3, label=_label(a, s))
                    for n, m in zip(x, y, strict=True) if notes else ():
                        ax.annotate(notes((a, n, s)), (n, m), fontsize=7, xytext=(3, 3), textcoords="offset points")
            ax.set_xscale("log", base=2)
            ax.set_xlabel("egos N")
            ax.set_ylabel(ylabel)
            if ylim:  # rates: an interval wider than [0, 1] (two seeds) is cut at the axis
                ax.set_ylim(*ylim)
            ax.set_title(title)
            ax.legend(fontsize=8)
            fig.tight_layout()
            fig.savefig(root / file, dpi=100)
            plt.close(fig)
            plots[title] = file

        line_plot("throughput.png", "train_agent_steps_per_s", "training agent-steps/s", "Training throughput vs N")
        line_plot("env_throughput.png", "env_agent_steps_per_s", "env agent-steps/s", "Env throughput vs N")
        line_plot(
            "cost_per_agent_step.png",
            "us_per_agent_step_train",
            "µs per agent-step (training)",
            "Cost per agent-step vs N",
        )
        line_plot(
            "final_success.png",
            "success",
            "eval success rate (95 % interval over seeds)",
            "Final success vs N",
            reference="success",
            ylim=(-0.05, 1.05),
        )
        line_plot(
            "final_collision.png",
            "collision",
            "eval collision rate (95 % interval over seeds)",
            "Final collision rate vs N",
            reference="collision",
            ylim=(-0.05, 1.05),
        )
        if cfg.thresholds and reached["best"] > 0:
            q = float(cfg.thresholds[0])
            line_plot(
                "time_to_success.png",
                None,
                f"training wall s to {q:g} x best final success",
                "Wall time to a given success vs N",
                values=lambda key: reached["groups"][key][q]["wall_s"],
                notes=lambda key: f"{reached['groups'][key][q]['reached']}/{reached['groups'][key][q]['cells']}",
            )

        all_n = sorted({x["n_agents"] for x in results})

        def curve_plot(file, title, xlabel, ylabel, points, **style):
            """One panel per (algorithm, parameters), a line per cell coloured by N; `points(cell)`
            gives its (x, y) pairs."""
            fig, axes = plt.subplots(1, len(modes), figsize=(4.5 * len(modes), 3.5), squeeze=False)
            ylim = style.pop("ylim", None)
            for ax, (a, s) in zip(axes[0], modes, strict=True):
                for n in all_n:
                    cells_n = [x for x in results if (x["algo"], x["n_agents"], x["share_params"]) == (a, n, s)]
                    for k, r in enumerate(cells_n):
                        pts = points(r)
                        if pts:
                            ax.plot(
                                *zip(*pts, strict=True),
                                color=f"C{all_n.index(n)}",
                                alpha=0.8,
                                label=f"N={n}" if k == 0 else None,
                                **style,
                            )
                ax.set_xlabel(xlabel)
                ax.set_ylabel(ylabel)
                if ylim:
                    ax.set_ylim(*ylim)
                ax.set_title(f"{title} ({_label(a, s)})", fontsize=9)
                if ax.get_legend_handles_labels()[1]:
                    ax.legend(fontsize=7)
            fig.tight_layout()
            fig.savefig(root / file, dpi=100)
            plt.close(fig)
            plots[title] = file

        curve_plot(
            "learning_curves.png",
            "Learning curves",
            "frames",
            "training episode return",
            lambda r: [(c["frames"], c["episode_return"]) for c in r["curve"] if "episode_return" in c],
        )
        curve_plot(
            "eval_curves.png",
            "Evaluated success by frames",
            "frames (scene steps)",
            "eval success rate",
            lambda r: [(c["frames"], c["success"]) for c in r.get("eval_curve", [])],
            marker="o",
            ylim=(-0.05, 1.05),
        )
        curve_plot(
            "eval_curves_agent_steps.png",
            "Evaluated success by agent-steps",
            "agent-steps",
            "eval success rate",
            lambda r: [
                (c.get("agent_steps", c["frames"] * r["n_agents"]), c["success"]) for c in r.get("eval_curve", [])
            ],
            marker="o",
            ylim=(-0.05, 1.05),
        )
        curve_plot(
            "eval_curves_wall.png",
            "Evaluated success by wall time",
            "training wall s",
            "eval success rate",
            lambda r: [(c["wall_s"], c["success"]) for c in r.get("eval_curve", []) if c.get("wall_s") is not None],
            marker="o",
            ylim=(-0.05, 1.05),
        )

    names = ", ".join(ALGO_LABELS.get(a, a) for a in algos(cfg))
    modes = {bool(r.get("eval_deterministic", True)) for r in results} or {bool(cfg.eval_deterministic)}
    acting = {
        frozenset({True}): "deterministic",
        frozenset({False}): "sampled (actions drawn from the policy, seeded)",
    }.get(frozenset(modes), "deterministic (some cells) and sampled (others: see results.csv)")
    lines = [f"# Scaling study `{cfg.name}`", ""]
    findings = root / "findings.md"
    if findings.is_file():
        lines += [findings.read_text().strip(), ""]
    lines += [
        "## Setup",
        "",
        f"{names} on `{cfg.scenario}`, {cfg.frames} training frames per cell (a frame is one step of one "
        f"scene, N agent-steps), {cfg.num_envs} scenes per simulation, respawn "
        f"{'on' if cfg.respawn else 'off'} in training, seeds {list(cfg.seeds)}; {len(results)} of "
        f"{len(cells(cfg))} cells done, {cfg.parallel} at a time on this machine. Evaluation: "
        f"{cfg.eval_episodes} {acting} episodes (one mission per ego, no respawn) of each of "
        f"{_points(results)} checkpoints per cell, on evaluation seeds of each training seed's own; the "
        "last checkpoint's is the final result.",
        "",
        "Values are the mean over seeds ± the half-width of its 95 % Student-t interval (no interval "
        "for one seed). *Δ last*: the change of success between the last two evaluated checkpoints, "
        "per seed, then its mean and interval over seeds; an interval that holds 0 and is narrow says the "
        "curve has flattened, a wide one that the seeds disagree. *Late success*: each seed's mean success over "
        f"its last {cfg.late_points} evaluated checkpoints (`late_points`; fewer where it has fewer), then the "
        "mean and interval over seeds: where a curve swings from checkpoint to checkpoint, a steadier figure "
        "of what the budget's late training gives than the last checkpoint alone. *To q x best*: training wall seconds "
        f"and agent-steps to the first checkpoint at q times the best group's final success "
        f"({reached['best']:.2f}), means over the seeds that reached it (how many did, in brackets); "
        "the plot of it marks the same counts.",
        "",
    ]
    qs = [float(q) for q in cfg.thresholds]
    head = (
        "| algo | N | params | seeds | env agent-steps/s | train agent-steps/s | µs/agent-step | peak RSS MB "
        "| wall s | success | collision | Δ last | late success | "
        + " | ".join(f"to {q:g} x best: s, agent-steps" for q in qs)
        + " |"
    )
    lines += [head, "|" + "---|" * (13 + len(qs))]
    for (a, n, s), row in table.items():
        cols = [
            _fmt(row[k], d)
            for k, d in [
                ("env_agent_steps_per_s", 0),
                ("train_agent_steps_per_s", 0),
                ("us_per_agent_step_train", 0),
                ("peak_rss_mb", 0),
                ("wall_s", 0),
                ("success", 2),
                ("collision", 2),
                ("last_step", 2),
                ("late_success", 2),
            ]
        ]
        for q in qs:
            hit = reached["groups"][(a, n, s)].get(q)
            if hit is None:  # no success anywhere: no level
                cols.append("-")
                continue
            wall = "-" if hit["wall_s"] is None else f"{hit['wall_s']:.0f} s"
            steps = "" if hit["agent_steps"] is None else f", {hit['agent_steps'] / 1e6:.2f}M"
            cols.append(f"{wall}{steps} ({hit['reached']}/{hit['cells']})")
        lines.append(
            f"| {ALGO_LABELS.get(a, a)} | {n} | {'shared' if s else 'independent'} | {row['seeds']} | "
            + " | ".join(cols)
            + " |"
        )
    if baselines:
        lines += [
            "",
            "## Baselines at each N",
            "",
            "The zoo's drivers on the same evaluation episodes (those of every training seed): how hard "
            "the task is at each N. Brackets: 95 % bootstrap interval over episodes. They appear dashed "
            "in the success and collision plots.",
            "",
            "| baseline | N | episodes | success | collision | off-road |",
            "|---|---|---|---|---|---|",
        ]
        for b in sorted(baselines, key=lambda b: (b["baseline"], b["n_agents"])):
            e, ci = b["eval"], b["eval"]["ci95"]
            lines.append(
                f"| `{b['baseline']}` | {b['n_agents']} | {e['episodes']} | {e['success']:.2f} "
                f"[{ci['success'][0]:.2f}, {ci['success'][1]:.2f}] | {e['collision']:.2f} "
                f"[{ci['collision'][0]:.2f}, {ci['collision'][1]:.2f}] | {e['off_road']:.2f} |"
            )
    lines += [
        "",
        "## Cells",
        "",
        "| cell | frames | train agent-steps/s | success | collision | return |",
        "|---|---|---|---|---|---|",
    ]
    for r in results:
        e = r["eval"]
        lines.append(
            f"| {r['name']} | {r['train_frames']} | {STATS['train_agent_steps_per_s'](r):.0f} | {e['success']:.2f} "
            f"| {e['collision']:.2f} | {e['return']:.2f} |"
        )
    failed = sorted(
        p.name[: -len(".error.txt")]
        for p in (root / "cells").glob("*.error.txt")
        if not (root / "cells" / p.name.replace(".error.txt", ".json")).is_file()
    )
    if failed:
        lines += ["", f"Failed cells (rerun to retry): {', '.join(failed)}"]
    lines += [""] + [f"## {title}\n\n![{title}]({file})\n" for title, file in plots.items()]
    lines += ["Raw data: `results.csv`, `eval_curves.csv`, `results.json` (with per-iteration learning curves)."]
    report = root / "report.md"
    report.write_text("\n".join(lines) + "\n")
    return report


USAGE = (
    "usage: marl-drive study scaling [key=value ...] (name=, n_agents=[..], share_params=[..], "
    "seeds=[..], algo=, scenario=, frames=, eval_episodes=, train_args=[..]); --help: every key"
)

SCALING_EXAMPLES = (
    "marl-drive study scaling name=quick n_agents=[1,2,4] seeds=[0] frames=2000",
    "marl-drive study scaling name=scaling n_agents=[1,2,4,8,16] share_params=[true,false] seeds=[0,1,2] "
    "algo=ppo scenario=merge frames=20000",
    "marl-drive study scaling name=sac-cont algo=sac 'train_args=[env.action=continuous, model=small]' timeout_s=1800",
)


def scaling_help() -> str:
    """`marl-drive study scaling --help`: the module docstring, every key (defaults and
    descriptions from ScalingConfig) and examples."""
    from .train.config import schema_help

    return "\n".join(
        [
            "usage: marl-drive study scaling [key=value ...]",
            "",
            __doc__.strip(),
            "",
            "keys (ScalingConfig in marl_drive/study.py):",
            *schema_help(ScalingConfig),
            "",
            "examples:",
            *(f"  {e}" for e in SCALING_EXAMPLES),
        ]
    )


def main(argv=()) -> int:
    argv = list(argv)
    wants_help = any(a in ("-h", "--help") for a in argv)
    if argv and argv[0] == "scaling" and wants_help:
        print(scaling_help())
        return 0
    if not argv or argv[0] != "scaling":
        print(
            USAGE + "\n  scaling: how cost and learning change with the number of egos",
            file=sys.stdout if wants_help else sys.stderr,
        )
        return 0 if wants_help else 2
    try:
        cfg = parse(argv[1:])
        result = sweep(cfg, log=lambda m: print(m, flush=True))
    except ConfigError as exc:
        print(f"marl-drive study: error: {exc}", file=sys.stderr)
        return 2
    return 1 if result["failed"] else 0


if __name__ == "__main__":
    sys.exit(_cell_main(sys.argv[1]))

"""`marl-drive study scaling`: how cost and learning change with the number of egos.

    marl-drive study scaling name=scaling n_agents=[1,2,4,8,16] share_params=[true,false] \\
        seeds=[0,1,2] algo=ppo scenario=merge frames=20000

Each cell (N egos x shared / per-ego parameters x seed) runs in its own subprocess (one
SUMO per process; a crash loses only that cell) and writes study/<name>/cells/<cell>.json:
env agent-steps/s (random actions, no learning), training frames/s, peak RSS, wall time,
the training episode metrics per iteration (the learning curve) and evaluations of up to
`eval_points` checkpoints along the run (the last one included). A cell whose JSON exists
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
import time
from dataclasses import dataclass, field
from pathlib import Path

from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

from .train.config import ConfigError


@dataclass
class ScalingConfig:
    """`marl-drive study scaling` arguments (key=value)."""

    name: str = "scaling"  # the study's folder: <root>/<name>
    n_agents: list = field(default_factory=lambda: [1, 2, 4, 8, 16])  # ego counts N, one cell row each
    share_params: list = field(default_factory=lambda: [True, False])  # shared and / or per-ego networks
    seeds: list = field(default_factory=lambda: [0, 1, 2])  # a cell per seed
    algo: str = "ppo"  # dqn, ppo, mappo or sac
    scenario: str = "merge"  # a scenario preset (marl_drive/configs/scenario, or a --config-dir of yours)
    frames: int = 20_000  # training frames (env steps) per cell
    env_steps: int = 300  # env steps of the random-action throughput measurement
    eval_episodes: int = 3  # deterministic episodes per evaluated checkpoint
    eval_points: int = 3  # checkpoints evaluated per cell at most, evenly spread (the last included)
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
    if out.eval_points < 1 or out.eval_episodes < 1:
        raise ConfigError(f"eval_points={out.eval_points}, eval_episodes={out.eval_episodes}: both must be at least 1")
    return out


def cell_name(n: int, shared: bool, seed: int) -> str:
    return f"n{n:02d}-{'shared' if shared else 'independent'}-s{seed}"


def cells(cfg: ScalingConfig) -> list[dict]:
    """Every cell of the grid, N x parameters x seed, in the order the sweep runs them."""
    return [
        {"n_agents": int(n), "share_params": bool(s), "seed": int(seed), "name": cell_name(int(n), bool(s), int(seed))}
        for n in cfg.n_agents
        for s in cfg.share_params
        for seed in cfg.seeds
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


def training_overrides(cfg: ScalingConfig, cell: dict, run_dir: Path) -> list[str]:
    """The training overrides of one cell: its N, parameters and seed, the frame budget,
    checkpoints for `eval_points`, collection in the cell's process, then `train_args`."""
    fpb = max(16, min(1000, cfg.frames // 4))  # a few iterations even on tiny budgets
    iterations = -(-cfg.frames // fpb)
    every = checkpoint_every(iterations, cfg.eval_points)
    return [
        f"algo={cfg.algo}",
        f"scenario={cfg.scenario}",
        f"env.n_agents={cell['n_agents']}",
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
    # env throughput: random actions, no learning
    env = common.env_factory(cfg)()
    try:
        env.set_seed(int(cfg.seed))
        td = env.reset()
        steps, start = 0, time.perf_counter()
        from torchrl.envs.utils import step_mdp

        while steps < spec["env_steps"]:
            td = env.step(env.rand_action(td))
            steps += 1
            td = env.reset() if bool(td.get(("next", "done")).all()) else step_mdp(td)
        env_sps = steps * env.n_agents / (time.perf_counter() - start)
    finally:
        env.close()
    # training
    from .train.cli import train_from_config

    start = time.perf_counter()
    result = train_from_config(cfg)
    train_wall = time.perf_counter() - start
    frames = result["counters"].frames
    # evaluation of the checkpoints: the learning outcome by frames, the last one as the final
    env = common.spec_env(cfg)
    eval_curve = []
    try:
        for path in sorted((run_dir / "checkpoints").glob("iter_*.pt")):
            state = common.load_checkpoint(path)
            episodes, _ = common.run_episodes(
                env, common.eval_policy(state, env), spec["eval_episodes"], seed=spec["eval_seed"]
            )
            summary = common.summarise(episodes)
            eval_curve.append({"frames": state["counters"]["frames"], **summary["overall"]})
    finally:
        env.close()
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB -> MiB (Linux)
    n = int(cfg.env.n_agents)
    return {
        **{k: spec[k] for k in ("name", "n_agents", "share_params", "seed")},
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


def _cell_main(spec_path: str) -> int:
    spec = json.loads(Path(spec_path).read_text())
    result = run_cell(spec)
    out = Path(spec["out"])
    tmp = out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(result, indent=2))
    os.replace(tmp, out)  # the cell is done only once its whole result is there
    return 0


# -- the sweep ------------------------------------------------------------------------------------
def sweep(cfg: ScalingConfig, log=print) -> dict:
    """Run every cell not done yet (one subprocess each), then write the report."""
    from .train.config import compose

    root = Path(cfg.root) / cfg.name
    todo = cells(cfg)
    for cell in todo[:1]:  # bad training settings fail here, not in every cell
        compose(training_overrides(cfg, cell, root / "runs" / cell["name"]))
    (root / "cells").mkdir(parents=True, exist_ok=True)
    (root / "study.yaml").write_text(OmegaConf.to_yaml(OmegaConf.structured(cfg)))
    ran, skipped, failed, spent = [], [], [], []
    for k, cell in enumerate(todo, 1):
        out = root / "cells" / f"{cell['name']}.json"
        if out.is_file():
            skipped.append(cell["name"])
            log(f"[{k}/{len(todo)}] {cell['name']}: done before, skipped")
            continue
        remaining = sum(1 for c in todo[k - 1 :] if not (root / "cells" / f"{c['name']}.json").is_file())
        eta = f", ETA {sum(spent) / len(spent) * remaining / 60:.1f} min" if spent else ""
        log(f"[{k}/{len(todo)}] {cell['name']}: training {cfg.frames} frames of {cfg.algo} on {cfg.scenario}{eta}")
        run_dir = root / "runs" / cell["name"]
        if run_dir.exists():  # what a failed or interrupted attempt left: the cell starts clean
            shutil.rmtree(run_dir)
        spec = {
            **cell,
            "run_dir": str(run_dir),
            "out": str(out),
            "env_steps": cfg.env_steps,
            "eval_episodes": cfg.eval_episodes,
            "eval_seed": eval_seed(cfg, cell["seed"]),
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
        spent.append(time.perf_counter() - start)
        if code == 0 and out.is_file():
            ran.append(cell["name"])
            (root / "cells" / f"{cell['name']}.error.txt").unlink(missing_ok=True)
            r = json.loads(out.read_text())
            log(
                f"    {r['train_frames']} frames in {r['train_wall_s']:.1f} s "
                f"({r['train_frames_per_s']:.0f} frames/s), "
                f"env {r['env_agent_steps_per_s']:.0f} agent-steps/s, eval success {r['eval']['success']:.2f}"
            )
        else:
            failed.append(cell["name"])
            (root / "cells" / f"{cell['name']}.error.txt").write_text(err or f"exit code {code}")
            log(
                f"    FAILED (exit {code}): {(err or '').strip().splitlines()[-1:] or ''}; "
                f"see {root / 'cells' / (cell['name'] + '.error.txt')}"
            )
    report = write_report(cfg, root)
    log(f"report: {report}")
    return {"ran": ran, "skipped": skipped, "failed": failed, "report": str(report)}


# -- the report -------------------------------------------------------------------------------------
def load_results(root: Path) -> list[dict]:
    return [
        json.loads(p.read_text())
        for p in sorted((root / "cells").glob("n*-s*.json"))
        if not p.name.endswith(".spec.json")
    ]


def _group(results: list[dict]) -> dict:
    import numpy as np

    groups: dict[tuple, list] = {}
    for r in results:
        groups.setdefault((r["n_agents"], r["share_params"]), []).append(r)
    table = {}
    for key, rows in sorted(groups.items()):
        stats = {}
        for name, f in [
            ("env_agent_steps_per_s", lambda r: r["env_agent_steps_per_s"]),
            ("train_frames_per_s", lambda r: r["train_frames_per_s"]),
            ("us_per_agent_step_train", lambda r: r["us_per_agent_step_train"]),
            ("peak_rss_mb", lambda r: r["peak_rss_mb"]),
            ("wall_s", lambda r: r["wall_s"]),
            ("success", lambda r: r["eval"]["success"]),
            ("collision", lambda r: r["eval"]["collision"]),
            ("off_road", lambda r: r["eval"]["off_road"]),
            ("return", lambda r: r["eval"]["return"]),
        ]:
            values = np.array([f(r) for r in rows], float)
            stats[name] = (float(values.mean()), float(values.std(ddof=1)) if len(values) > 1 else 0.0)
        table[key] = {"seeds": len(rows), **stats}
    return table


def _points(results: list[dict]) -> str:
    """How many checkpoints the cells evaluated: "3", or "2 to 3" where cells differ."""
    counts = sorted({len(r.get("eval_curve", [])) for r in results})
    if not counts:
        return "0"
    return str(counts[0]) if len(counts) == 1 else f"{counts[0]} to {counts[-1]}"


def write_report(cfg: ScalingConfig, root: Path) -> Path:
    """report.md, results.csv, eval_curves.csv, results.json and the PNG plots of the cells
    done in `root`; returns the report's path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    results = load_results(root)
    table = _group(results)
    with open(root / "results.csv", "w", newline="") as f:
        keys = [
            "name",
            "n_agents",
            "share_params",
            "seed",
            "env_agent_steps_per_s",
            "train_frames",
            "train_frames_per_s",
            "us_per_agent_step_train",
            "us_per_agent_step_env",
            "peak_rss_mb",
            "wall_s",
        ]
        w = csv.writer(f)
        w.writerow(keys + ["success", "collision", "off_road", "return"])
        for r in results:
            w.writerow([r[k] for k in keys] + [r["eval"][k] for k in ("success", "collision", "off_road", "return")])
    with open(root / "eval_curves.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(
            [
                "name",
                "n_agents",
                "share_params",
                "seed",
                "frames",
                "success",
                "collision",
                "off_road",
                "route_completion",
                "return",
            ]
        )
        for r in results:
            for c in r.get("eval_curve", []):
                w.writerow(
                    [
                        r["name"],
                        r["n_agents"],
                        r["share_params"],
                        r["seed"],
                        c["frames"],
                        c["success"],
                        c["collision"],
                        c["off_road"],
                        c["route_completion"],
                        c["return"],
                    ]
                )
    (root / "results.json").write_text(json.dumps(results, indent=2))

    plots = {}
    if results:  # nothing to plot before the first cell is done
        modes = sorted({s for _, s in table}, reverse=True)
        label = lambda s: "shared" if s else "independent"  # noqa: E731

        def line_plot(file, metric, ylabel, title):
            fig, ax = plt.subplots(figsize=(5, 3.5))
            for s in modes:
                ns = sorted(n for n, ss in table if ss == s)
                mean = [table[(n, s)][metric][0] for n in ns]
                std = [table[(n, s)][metric][1] for n in ns]
                ax.errorbar(ns, mean, yerr=std, marker="o", capsize=3, label=label(s))
            ax.set_xscale("log", base=2)
            ax.set_xlabel("egos N")
            ax.set_ylabel(ylabel)
            ax.set_title(title)
            ax.legend()
            fig.tight_layout()
            fig.savefig(root / file, dpi=100)
            plt.close(fig)
            plots[title] = file

        line_plot("throughput.png", "train_frames_per_s", "training frames/s", "Training throughput vs N")
        line_plot("env_throughput.png", "env_agent_steps_per_s", "env agent-steps/s", "Env throughput vs N")
        line_plot(
            "cost_per_agent_step.png",
            "us_per_agent_step_train",
            "µs per agent-step (training)",
            "Cost per agent-step vs N",
        )
        line_plot("final_success.png", "success", "eval success rate", "Final success vs N")

        all_n = sorted({x["n_agents"] for x in results})

        def curve_plot(file, title, ylabel, points, **style):
            """One panel per parameter mode, a line per cell coloured by N; `points(cell)`
            gives its (frames, value) pairs."""
            fig, axes = plt.subplots(1, len(modes), figsize=(5 * len(modes), 3.5), squeeze=False)
            ylim = style.pop("ylim", None)
            for ax, s in zip(axes[0], modes, strict=True):
                for n in all_n:
                    for k, r in enumerate(x for x in results if x["n_agents"] == n and x["share_params"] == s):
                        pts = points(r)
                        if pts:
                            ax.plot(
                                *zip(*pts, strict=True),
                                color=f"C{all_n.index(n)}",
                                alpha=0.8,
                                label=f"N={n}" if k == 0 else None,
                                **style,
                            )
                ax.set_xlabel("frames")
                ax.set_ylabel(ylabel)
                if ylim:
                    ax.set_ylim(*ylim)
                ax.set_title(f"{title} ({label(s)})")
                if ax.get_legend_handles_labels()[1]:
                    ax.legend()
            fig.tight_layout()
            fig.savefig(root / file, dpi=100)
            plt.close(fig)

        curve_plot(
            "learning_curves.png",
            "Learning curves",
            "training episode return",
            lambda r: [(c["frames"], c["episode_return"]) for c in r["curve"] if "episode_return" in c],
        )
        plots["Learning curves per N"] = "learning_curves.png"
        curve_plot(
            "eval_curves.png",
            "Evaluated checkpoints",
            "eval success rate",
            lambda r: [(c["frames"], c["success"]) for c in r.get("eval_curve", [])],
            marker="o",
            ylim=(-0.05, 1.05),
        )
        plots["Evaluation success by frames per N"] = "eval_curves.png"

    lines = [
        f"# Scaling study `{cfg.name}`",
        "",
        f"{cfg.algo} on `{cfg.scenario}`, {cfg.frames} training frames per cell, seeds {list(cfg.seeds)}; "
        f"{len(results)} of {len(cells(cfg))} cells done. Values: mean ± std over seeds. Final evaluation: "
        f"{cfg.eval_episodes} deterministic episodes of the last checkpoint (`eval_curves.png`: of each "
        f"of {_points(results)} checkpoints per cell), on evaluation seeds of each training seed's own.",
        "",
        "| N | params | seeds | env agent-steps/s | train frames/s | µs/agent-step | peak RSS MB | wall s "
        "| success | collision | off-road | return |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for (n, s), row in table.items():
        cols = [
            f"{row[k][0]:.{d}f} ± {row[k][1]:.{d}f}"
            for k, d in [
                ("env_agent_steps_per_s", 0),
                ("train_frames_per_s", 0),
                ("us_per_agent_step_train", 0),
                ("peak_rss_mb", 0),
                ("wall_s", 1),
                ("success", 2),
                ("collision", 2),
                ("off_road", 2),
                ("return", 2),
            ]
        ]
        lines.append(f"| {n} | {label(s)} | {row['seeds']} | " + " | ".join(cols) + " |")
    lines += [
        "",
        "## Cells",
        "",
        "| cell | frames | train frames/s | success | collision | return |",
        "|---|---|---|---|---|---|",
    ]
    for r in results:
        e = r["eval"]
        lines.append(
            f"| {r['name']} | {r['train_frames']} | {r['train_frames_per_s']:.0f} | {e['success']:.2f} "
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
    lines += ["Raw data: `results.csv`, `results.json`, `cells/*.json` (with per-iteration learning curves)."]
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

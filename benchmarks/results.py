"""The results table (results/table.md, docs/results.md): PPO, DQN and SAC trained on merge,
loop, intersection and roundabout with lane actions, and PPO and SAC on merge and loop with
continuous actions (`env.action=continuous`); 4 egos, shared parameters, 8 scenes per
simulation, three training seeds per row, each seed evaluated on the same 20 episodes as the
baselines of that action type (random, keep_lane and sumo; continuous: keep_lane, a pure
pursuit driver, and sumo).

    python benchmarks/results.py train                 # every run not yet trained (two at a time)
    python benchmarks/results.py train ppo-merge       # the three seeds of one row
    python benchmarks/results.py train ppo-merge-s1    # one run
    python benchmarks/results.py train sac-loop-continuous   # a continuous-control row
    python benchmarks/results.py ship                  # slim checkpoints -> results/checkpoints/
    python benchmarks/results.py table                 # evaluate and write results/table.{md,json}

`table` evaluates the shipped checkpoints in `results/checkpoints/` with `marl-drive eval`, so
anyone can reproduce a row without training:

    marl-drive eval checkpoint=results/checkpoints/ppo-merge-s0.pt episodes=20 seeds=[0]

Training uses the library's defaults (a scenario's training preset included) plus RECIPE, and ROW_ARGS
for the rows that need more.
Wall time is the run's own `elapsed_s` (its last CSV row), with as many runs sharing the
machine as `--parallel` says (two on the 2-core developer machine). Each row's budget is in
FRAMES (env steps of one scene).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import statistics
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "results"
DOCS_PAGE = ROOT / "docs" / "results.md"  # shows the table between these markers
TABLE_START, TABLE_END = "<!-- results-table -->", "<!-- /results-table -->"
RUNS_DIR = OUT / "runs"  # full run folders (gitignored); checkpoints/ holds the shipped slim ones
SEEDS = (0, 1, 2)
# the tables: (scenario, action type) -> the algorithms trained there and the baselines beside them
TABLES = {
    ("merge", "lane"): (("ppo", "dqn", "sac"), ("sumo", "keep_lane", "random")),
    ("loop", "lane"): (("ppo", "dqn", "sac"), ("sumo", "keep_lane", "random")),
    ("intersection", "lane"): (("ppo", "dqn", "sac"), ("sumo", "keep_lane", "random")),
    ("roundabout", "lane"): (("ppo", "dqn", "sac"), ("sumo", "keep_lane", "random")),
    ("merge", "continuous"): (("ppo", "sac"), ("sumo", "keep_lane")),
    ("loop", "continuous"): (("ppo", "sac"), ("sumo", "keep_lane")),
}
# env steps per run (x 4 egos = agent-steps)
DEFAULT_FRAMES = {"ppo": 200_000, "dqn": 40_000, "sac": 40_000}
FRAMES: dict[str, int] = {  # per row, where it differs from DEFAULT_FRAMES
    # the intersection presets' PPO (4,000-step batches) and DQN (prioritised replay) settle
    # later than the others
    "ppo-intersection": 1_200_000,
    "dqn-intersection": 400_000,
    "sac-intersection": 200_000,
    "ppo-merge-continuous": 400_000,
    "ppo-loop-continuous": 400_000,
    "sac-merge-continuous": 100_000,
    "sac-loop-continuous": 100_000,
}
# per row, beside RECIPE: SAC with continuous actions draws brakes in [-1, 1] (below 0: no
# brake), so that its untrained actor drives instead of braking (docs/results.md), and makes
# 8 times the default updates
ROW_ARGS: dict[str, list[str]] = {
    f"sac-{scenario}-continuous": ["model.action_low=[0,-1,-1]", "algo.updates_per_batch=64"]
    for scenario in ("merge", "loop")
}
EVAL_EPISODES = 20
EVAL = [f"episodes={EVAL_EPISODES}", "seeds=[0]", "video=false"]  # the same 20 episodes for every policy
RECIPE = [
    "env.n_agents=4",
    "env.num_envs=8",
    "model.share_params=true",
    "logger.progress_bar=false",
    "logger.wandb=false",
]


def table_name(scenario: str, action: str) -> str:
    """`merge` (lane actions) or `merge-continuous`: the key of a table and the tail of its rows' names."""
    return scenario if action == "lane" else f"{scenario}-{action}"


def action_args(action: str) -> list[str]:
    """The override of a non-default action type (`env.action=continuous`); none for lane actions."""
    return [] if action == "lane" else [f"env.action={action}"]


def row_name(algo: str, scenario: str, action: str) -> str:
    return f"{algo}-{table_name(scenario, action)}"


def rows() -> list[str]:
    return [row_name(a, s, act) for (s, act), (algos, _) in TABLES.items() for a in algos]


def parse_row(row: str) -> tuple[str, str, str]:
    """`sac-loop-continuous` -> ("sac", "loop", "continuous"); `ppo-merge` -> ("ppo", "merge", "lane")."""
    algo, rest = row.split("-", 1)
    scenario, _, action = rest.partition("-")
    return algo, scenario, action or "lane"


def runs_of(selection) -> list[str]:
    """Run names (`ppo-merge-s0`) for rows (`ppo-merge`: every seed) or runs."""
    every = [f"{r}-s{seed}" for r in rows() for seed in SEEDS]
    out = []
    for name in selection or rows():
        if name in every:
            out.append(name)
        elif name in rows():
            out += [f"{name}-s{seed}" for seed in SEEDS]
        else:
            raise SystemExit(f"unknown row or run {name!r}; rows: {rows()}, runs: ROW-s{{{','.join(map(str, SEEDS))}}}")
    return out


def budget(run: str) -> int:
    row = run.rsplit("-s", 1)[0]
    return FRAMES.get(row, DEFAULT_FRAMES[parse_row(row)[0]])


def marl_drive(*args) -> list[str]:
    return [sys.executable, "-m", "marl_drive.cli", *args]


def train_command(run: str, frames: int) -> list[str]:
    row, seed = run.rsplit("-s", 1)
    algo, scenario, action = parse_row(row)
    return marl_drive(
        "train",
        f"algo={algo}",
        f"scenario={scenario}",
        *action_args(action),
        f"seed={seed}",
        f"collector.total_frames={frames}",
        f"run_dir={(RUNS_DIR / run).relative_to(ROOT)}",
        *RECIPE,
        *ROW_ARGS.get(row, []),
    )


def logged(run: Path, key: str) -> float | None:
    """The last value of `key` in the run's CSV log."""
    files = sorted(run.glob(f"csv/**/{key}.csv"))
    if not files:
        return None
    with open(files[0]) as f:
        values = [float(r[-1]) for r in csv.reader(f) if r]
    return values[-1] if values else None


def training_seconds(run: Path, frames: int) -> float | None:
    """The run's own clock (`elapsed_s`) up to `frames`, summed over resumed segments
    (a resumed run's clock starts again from zero)."""
    files = sorted(run.glob("csv/**/elapsed_s.csv"))
    if not files:
        return None
    with open(files[0]) as f:
        points = [(float(r[0]), float(r[-1])) for r in csv.reader(f) if r]
    total, last = 0.0, 0.0
    for frame, t in points:
        if frame > frames:
            break
        if t < last:  # a new segment
            total += last
        last = t
    return total + last


def train_one(run_name: str, frames: int) -> dict:
    run = RUNS_DIR / run_name
    done = run / "train.json"
    if done.is_file():
        print(f"{run_name}: trained already ({done})")
        return json.loads(done.read_text())
    cmd = train_command(run_name, frames)
    if (run / "checkpoints" / "latest").is_file():
        cmd.append(f"resume={run}")
    run.mkdir(parents=True, exist_ok=True)
    print(f"{run_name}: {' '.join(cmd[2:])}", flush=True)
    t0 = time.perf_counter()
    with open(run / "train.log", "a") as log:
        rc = subprocess.call(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=ROOT)
    if rc != 0:
        raise SystemExit(f"{run_name}: training failed (exit {rc}); see {run / 'train.log'}")
    done_frames = int(logged(run, "frames") or 0)
    info = {
        "run": run_name,
        "frames": done_frames,
        "wall_s": training_seconds(run, done_frames),
        "process_s": time.perf_counter() - t0,
        "command": " ".join(cmd[2:]),
    }
    done.write_text(json.dumps(info, indent=2))
    print(f"{run_name}: {info['frames']} frames in {info['wall_s']:.0f} s", flush=True)
    return info


def train(args) -> None:
    todo = runs_of(args.runs)
    with ThreadPoolExecutor(args.parallel) as pool:
        list(pool.map(lambda n: train_one(n, args.frames or budget(n)), todo))


def ship(args) -> None:
    """Slim checkpoints (networks, config, counters; no optimiser or replay buffer)."""
    import torch

    sys.path.insert(0, str(ROOT))
    from marl_drive.train.checkpoints import load_checkpoint

    folder = OUT / "checkpoints"
    folder.mkdir(parents=True, exist_ok=True)
    for name in runs_of(args.runs):
        run = RUNS_DIR / name
        if not (run / "checkpoints").is_dir():
            print(f"{name}: not trained, skipped")
            continue
        state = load_checkpoint(run)  # the latest complete checkpoint
        frames = int(state["counters"]["frames"])
        slim = {k: state[k] for k in ("networks", "config", "algo", "counters", "format")}
        slim["config"]["run_dir"] = slim["config"]["resume"] = None  # this machine's paths
        slim["train"] = {
            "run": name,
            "frames": frames,
            "wall_s": training_seconds(run, frames),
            "command": " ".join(train_command(name, frames)[2:]),
        }
        torch.save(slim, folder / f"{name}.pt")
        print(f"{name}: {folder / f'{name}.pt'} ({(folder / f'{name}.pt').stat().st_size / 1e3:.0f} kB)")


def evaluate(args: list[str], out: Path, newer_than: Path | None = None) -> dict:
    """`marl-drive eval` into `out`; an existing `out` newer than `newer_than` is reused."""
    if out.is_file() and (newer_than is None or out.stat().st_mtime > newer_than.stat().st_mtime):
        return json.loads(out.read_text())
    subprocess.run(marl_drive("eval", *args, *EVAL, f"out={out}"), check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
    return json.loads(out.read_text())


def _spread(values: list[float]) -> str:
    return f"{statistics.fmean(values):.2f} ({min(values):.2f}-{max(values):.2f})"


def baseline_row(name: str, summary: dict) -> tuple[str, dict]:
    o, w = summary["overall"], summary["wilson95"]
    rate = lambda k: f"{o[k]:.2f} [{w[k][0]:.2f}, {w[k][1]:.2f}]"  # noqa: E731
    line = f"| `{name}` baseline | - | - | - | {rate('success')} | {rate('collision')} | {o['mean_speed']:.1f} |"
    return line, {"policy": name, "success": o["success"], "collision": o["collision"], "mean_speed": o["mean_speed"]}


def trained_row(algo: str, seeds: list[dict]) -> tuple[str, dict]:
    """One row from each seed's evaluation and training record: mean over seeds with the
    lowest and highest seed in brackets."""
    success = [s["eval"]["overall"]["success"] for s in seeds]
    collision = [s["eval"]["overall"]["collision"] for s in seeds]
    speed = statistics.fmean(s["eval"]["overall"]["mean_speed"] for s in seeds)
    frames = {s["train"]["frames"] for s in seeds}
    walls = [s["train"]["wall_s"] for s in seeds if s["train"].get("wall_s")]
    wall = f"{statistics.fmean(walls) / 60:.1f} min" if walls else "-"
    frames_text = ", ".join(f"{f:,}" for f in sorted(frames))
    line = (
        f"| {algo.upper()} | {len(seeds)} | {frames_text} | {wall} | {_spread(success)} | {_spread(collision)} "
        f"| {speed:.1f} |"
    )
    data = {
        "policy": algo,
        "seeds": [s["train"]["run"] for s in seeds],
        "frames": sorted(frames),
        "wall_s": walls,
        "success": success,
        "collision": collision,
        "success_mean": statistics.fmean(success),
        "collision_mean": statistics.fmean(collision),
        "mean_speed": speed,
    }
    return line, data


def table(args) -> None:
    import torch

    evals = OUT / "eval"
    evals.mkdir(parents=True, exist_ok=True)
    lines: list[str] = []
    data: dict[str, list[dict]] = {}
    for (scenario, action), (algos, baselines) in TABLES.items():
        name = table_name(scenario, action)
        actions = "" if action == "lane" else f", {action} actions"
        lines += [
            f"**{scenario}**{actions} (4 egos, {EVAL_EPISODES} evaluation episodes per policy and seed)",
            "",
            "| policy | seeds | frames | wall time | success | collision | mean speed m/s |",
            "|---|---|---|---|---|---|---|",
        ]
        data[name] = []
        env_args = [f"scenario={scenario}", "env.n_agents=4", *action_args(action)]
        for base in baselines:
            s = evaluate([f"policy={base}", *env_args], evals / f"{base}-{name}.json")
            line, d = baseline_row(base, s)
            lines.append(line)
            data[name].append(d)
        for algo in algos:
            seeds = []
            for seed in SEEDS:
                ckpt = OUT / "checkpoints" / f"{row_name(algo, scenario, action)}-s{seed}.pt"
                if ckpt.is_file():
                    ev = evaluate([f"checkpoint={ckpt.relative_to(ROOT)}"], evals / f"{ckpt.stem}.json", ckpt)
                    info = torch.load(ckpt, map_location="cpu", weights_only=False)["train"]
                    seeds.append({"eval": ev, "train": info})
            if not seeds:
                lines.append(f"| {algo.upper()} | not trained | | | | | |")
                continue
            line, d = trained_row(algo, seeds)
            lines.append(line)
            data[name].append(d)
        lines.append("")
    lines.append(
        "Trained rows: mean over the training seeds, the lowest and highest seed in brackets. Baselines: "
        "rate over ego-episodes with its 95 % Wilson interval."
    )
    text = "\n".join(lines)
    (OUT / "table.md").write_text(text + "\n")
    (OUT / "table.json").write_text(json.dumps(data, indent=2))
    page = DOCS_PAGE.read_text()
    start, end = page.index(TABLE_START) + len(TABLE_START), page.index(TABLE_END)
    DOCS_PAGE.write_text(page[:start] + "\n" + text + "\n" + page[end:])
    print(text)
    print(f"written: {OUT / 'table.md'}, {OUT / 'table.json'}, the table in {DOCS_PAGE.relative_to(ROOT)}")


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="cmd", required=True)
    for name, fn in (("train", train), ("ship", ship), ("table", table)):
        p = sub.add_parser(name)
        p.add_argument("runs", nargs="*", help="rows (ppo-merge: every seed) or runs (ppo-merge-s1); default: all")
        p.set_defaults(fn=fn)
    sub.choices["train"].add_argument(
        "--frames", type=int, default=None, help="budget of every run trained (default: the table's, see FRAMES)"
    )
    sub.choices["train"].add_argument("--parallel", type=int, default=2)
    args = parser.parse_args(argv)
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    args.fn(args)


if __name__ == "__main__":
    main()

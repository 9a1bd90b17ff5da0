"""The results table (results/table.md, docs/results.md): PPO, DQN and SAC trained on loop,
merge and intersection (4 egos, shared parameters), evaluated beside the random, keep_lane
and sumo baselines.

    python benchmarks/results.py train            # every run not yet trained (two at a time)
    python benchmarks/results.py train ppo-merge  # one run
    python benchmarks/results.py ship             # slim checkpoints -> results/checkpoints/
    python benchmarks/results.py table            # evaluate and write results/table.{md,json}

`table` evaluates the shipped checkpoints in `results/checkpoints/` (what the table
comes from) with `marl-drive eval`, so anyone can reproduce it without training:

    marl-drive eval checkpoint=results/checkpoints/ppo-merge.pt episodes=5 seeds=[0,1,2]

Training uses the recipe below: the default configs plus a larger collision / off-road
penalty (-100 instead of -20), one collection worker per run so that two runs share a
2-core machine. Wall time is the run's own `elapsed_s` (its last CSV row), measured with
two runs sharing the machine. Each run's budget is in FRAMES (40k where not named);
`--frames` gives every run it trains another one.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "results"
RUNS_DIR = OUT / "runs"  # full run folders (gitignored); checkpoints/ holds the shipped slim ones
ALGOS = ("ppo", "dqn", "sac")
SCENARIOS = ("merge", "loop", "intersection")
BASELINES = ("sumo", "keep_lane", "random")
# env steps per run (x 4 egos = agent-steps): the budgets of the results table
FRAMES = {"ppo-merge": 150_000, "ppo-loop": 100_000, "ppo-intersection": 300_000, "sac-intersection": 200_000}
DEFAULT_FRAMES = 40_000
EVAL = ["episodes=5", "seeds=[0,1,2]", "video=false"]
RECIPE = [
    "env.n_agents=4",
    "model.share_params=true",
    "seed=0",
    "logger.progress_bar=false",
    "++env.overrides.reward_weights={progress:1.0,collision:-100.0,off_road:-100.0,goal:20.0}",
]


def names(selection) -> list[str]:
    every = [f"{a}-{s}" for s in SCENARIOS for a in ALGOS]
    for name in selection:
        if name not in every:
            raise SystemExit(f"unknown run {name!r}; choose from {every}")
    return list(selection) or every


def marl_drive(*args) -> list[str]:
    return [sys.executable, "-m", "marl_drive.cli", *args]


def train_command(name: str, frames: int) -> list[str]:
    algo, scenario = name.split("-", 1)
    return marl_drive(
        "train",
        f"algo={algo}",
        f"scenario={scenario}",
        f"collector.total_frames={frames}",
        f"run_dir={(RUNS_DIR / name).relative_to(ROOT)}",
        *RECIPE,
    )


def logged(run: Path, key: str, frames: int | None = None) -> float | None:
    """The value of `key` in the run's CSV log at `frames` (default: its last row)."""
    files = sorted(run.glob(f"csv/**/{key}.csv"))
    if not files:
        return None
    with open(files[0]) as f:
        rows = [(float(r[0]), float(r[-1])) for r in csv.reader(f) if r]
    if frames is not None:
        rows = [r for r in rows if r[0] <= frames]
    return rows[-1][1] if rows else None


def training_seconds(run: Path, frames: int) -> float | None:
    """The run's own clock (`elapsed_s`) up to `frames`, summed over resumed segments
    (a resumed run's clock starts again from zero)."""
    files = sorted(run.glob("csv/**/elapsed_s.csv"))
    if not files:
        return None
    with open(files[0]) as f:
        rows = [(float(r[0]), float(r[-1])) for r in csv.reader(f) if r]
    total, last = 0.0, 0.0
    for frame, t in rows:
        if frame > frames:
            break
        if t < last:  # a new segment
            total += last
        last = t
    return total + last


def train_one(name: str, frames: int) -> dict:
    run = RUNS_DIR / name
    done = run / "train.json"
    if done.is_file():
        print(f"{name}: trained already ({done})")
        return json.loads(done.read_text())
    cmd = train_command(name, frames)
    if (run / "checkpoints" / "latest").is_file():
        cmd.append(f"resume={run}")
    run.mkdir(parents=True, exist_ok=True)
    print(f"{name}: {' '.join(cmd[2:])}", flush=True)
    t0 = time.perf_counter()
    with open(run / "train.log", "a") as log:
        rc = subprocess.call(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=ROOT)
    if rc != 0:
        raise SystemExit(f"{name}: training failed (exit {rc}); see {run / 'train.log'}")
    done_frames = int(logged(run, "frames") or 0)
    info = {
        "run": name,
        "frames": done_frames,
        "wall_s": training_seconds(run, done_frames),
        "process_s": time.perf_counter() - t0,
        "command": " ".join(cmd[2:]),
    }
    done.write_text(json.dumps(info, indent=2))
    print(f"{name}: {info['frames']} frames in {info['wall_s']:.0f} s", flush=True)
    return info


def train(args) -> None:
    todo = names(args.runs)
    with ThreadPoolExecutor(args.parallel) as pool:
        list(pool.map(lambda n: train_one(n, args.frames or FRAMES.get(n, DEFAULT_FRAMES)), todo))


def ship(args) -> None:
    """Slim checkpoints (networks, config, counters; no optimiser or replay buffer)."""
    import torch

    sys.path.insert(0, str(ROOT))
    from marl_drive.train.common import load_checkpoint

    folder = OUT / "checkpoints"
    folder.mkdir(parents=True, exist_ok=True)
    for name in names(args.runs):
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


def row(label: str, summary: dict, frames="-", wall="-") -> tuple[str, dict]:
    o, ci = summary["overall"], summary["ci95"]

    def rate(k):
        lo, hi = ci[k] if ci[k] else (o[k], o[k])
        return f"{o[k]:.2f} [{lo:.2f}, {hi:.2f}]"

    line = f"| {label} | {frames} | {wall} | {rate('success')} | {rate('collision')} | {o['mean_speed']:.1f} |"
    return line, {"label": label, "frames": frames, "wall": wall, **{k: o[k] for k in o}, "ci95": ci}


def table(args) -> None:
    evals = OUT / "eval"
    evals.mkdir(parents=True, exist_ok=True)
    lines, data = [], {}
    for scenario in SCENARIOS:
        lines += [
            f"**{scenario}** (4 egos; success and collision rate with 95 % bootstrap intervals over 15 episodes)",
            "",
            "| policy | frames | wall time | success | collision | mean speed m/s |",
            "|---|---|---|---|---|---|",
        ]
        data[scenario] = []
        for base in BASELINES:
            s = evaluate(
                [f"policy={base}", f"scenario={scenario}", "env.n_agents=4"], evals / f"{base}-{scenario}.json"
            )
            line, d = row(f"`{base}` baseline", s)
            lines.append(line)
            data[scenario].append(d)
        for algo in ALGOS:
            ckpt = OUT / "checkpoints" / f"{algo}-{scenario}.pt"
            if not ckpt.is_file():
                lines.append(f"| {algo.upper()} | not trained | | | | |")
                continue
            s = evaluate([f"checkpoint={ckpt.relative_to(ROOT)}"], evals / f"{algo}-{scenario}.json", newer_than=ckpt)
            import torch

            info = torch.load(ckpt, map_location="cpu", weights_only=False)["train"]
            wall = f"{info['wall_s'] / 60:.1f} min" if info.get("wall_s") else "-"
            line, d = row(f"{algo.upper()} (trained)", s, f"{info['frames']:,}", wall)
            lines.append(line)
            data[scenario].append(d)
        lines.append("")
    text = "\n".join(lines)
    (OUT / "table.md").write_text(text + "\n")
    (OUT / "table.json").write_text(json.dumps(data, indent=2))
    print(text)
    print(f"written: {OUT / 'table.md'}, {OUT / 'table.json'}")


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="cmd", required=True)
    for name, fn in (("train", train), ("ship", ship), ("table", table)):
        p = sub.add_parser(name)
        p.add_argument("runs", nargs="*", help="e.g. ppo-merge; default: every run")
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

"""What recording episodes costs (`record=DIR`, marl_drive.replay): the recorder's own time
per core step, against the step itself, on the same scenario, seed and random lane actions.

For each case (scenario, egos, scenes) the core runs `--steps` steps from a reset; a scene
whose episode is over is restarted alone (`reset_scenes`, as collectors do), or the whole
simulation with one scene. Two figures of cost:
  own us / overhead   the recorder's work inside the env's calls (each step's frame, and
                      handing finished episodes to its writer), timed by the recorder in the
                      same run as the steps it is compared with (`Recorder.seconds`), so a
                      noisy machine slows both alike; the target is at most 10 %;
  writer us           CPU time of the writer thread (stacking and compressing each finished
                      episode, writing its file) per step: done beside the env, not in its calls;
  plain / recorded    wall time per step of a run without and one with recording (steps and
                      resets), the modes taking turns round after round, best of ROUNDS; on a
                      shared machine their difference is mostly noise.

  python benchmarks/recording_overhead.py [--steps 1500] [--out benchmarks/results/recording_overhead.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from marl_drive.envs import make_core  # noqa: E402
from marl_drive.replay import record  # noqa: E402

ROUNDS = 3
CASES = [("merge", 4, 1), ("intersection", 4, 1), ("merge", 4, 4)]  # scenario, egos, scenes
TARGET = 0.10


def run(scenario: str, n_agents: int, scenes: int, steps: int, folder: str | None) -> dict:
    core = make_core(scenario, n_agents=n_agents, seed=0, num_envs=scenes)
    recorder = record(core, folder) if folder else None
    rng = np.random.default_rng(0)
    actions = rng.integers(0, core.action_space.n, size=(steps, core.n))
    try:
        start = time.perf_counter()
        core.reset(0)
        for t in range(steps):
            core.step(actions[t])
            over = core.scene_over
            if over.any():
                if scenes == 1:
                    core.reset()
                else:
                    core.reset_scenes(over)
        elapsed = time.perf_counter() - start
        if recorder is not None:
            recorder.flush()
    finally:
        core.close()
    out = {"us_per_step": 1e6 * elapsed / steps}
    if recorder is not None:
        files = recorder.written
        own = recorder.seconds
        out.update(
            own_us=1e6 * own / steps,
            env_us=1e6 * (elapsed - own) / steps,
            overhead=own / (elapsed - own),
            writer_us=1e6 * recorder.write_seconds / steps,
            files=len(files),
            bytes_per_step=sum(os.path.getsize(f) for f in files) / steps,
        )
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=1500)
    p.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "recording_overhead.json"))
    args = p.parse_args(argv)
    best: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(ROUNDS):
            for case in CASES:
                for mode in ("plain", "recorded"):
                    folder = os.path.join(tmp, f"{'-'.join(map(str, case))}-{r}") if mode == "recorded" else None
                    got = run(*case, args.steps, folder)
                    key = (case, mode)
                    score = got.get("overhead", got["us_per_step"])
                    if key not in best or score < best[key].get("overhead", best[key]["us_per_step"]):
                        best[key] = got
    rows = []
    print(f"the recorder's cost per core step, random lane actions, best of {ROUNDS} x {args.steps} steps")
    print(
        f"{'scenario':<13} {'egos':>4} {'scenes':>6} {'step us':>8} {'own us':>7} {'overhead':>8} {'writer us':>9} "
        f"{'plain us':>9} {'recorded us':>11} {'files':>5} {'kB/step':>7}"
    )
    for case in CASES:
        plain, rec = best[(case, "plain")], best[(case, "recorded")]
        rows.append(
            {
                "scenario": case[0],
                "n_agents": case[1],
                "num_envs": case[2],
                "step_us": rec["env_us"],
                "own_us": rec["own_us"],
                "overhead": rec["overhead"],
                "writer_us": rec["writer_us"],
                "plain_us_per_step": plain["us_per_step"],
                "recorded_us_per_step": rec["us_per_step"],
                "files": rec["files"],
                "bytes_per_step": rec["bytes_per_step"],
            }
        )
        print(
            f"{case[0]:<13} {case[1]:>4} {case[2]:>6} {rec['env_us']:>8.0f} {rec['own_us']:>7.1f} "
            f"{100 * rec['overhead']:>7.1f}% {rec['writer_us']:>9.1f} {plain['us_per_step']:>9.0f} "
            f"{rec['us_per_step']:>11.0f} {rec['files']:>5} {rec['bytes_per_step'] / 1e3:>7.2f}"
        )
    ok = all(r["overhead"] <= TARGET for r in rows)
    print(f"{'PASS' if ok else 'FAIL'}: the recorder's own work is at most {100 * TARGET:.0f} % of the step time")
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(
            {
                "steps": args.steps,
                "rounds": ROUNDS,
                "machine": platform.machine(),
                "cpus": os.cpu_count(),
                "python": platform.python_version(),
                "target_overhead": TARGET,
                "pass": ok,
                "results": rows,
            },
            f,
            indent=2,
        )
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""PPO's minibatches two ways, on one real batch: the training script's slicing (a random
permutation of the batch split into minibatches, `marl_drive.train.ppo`) against a TorchRL
replay buffer with `SamplerWithoutReplacement` (how TorchRL's own PPO examples draw them).
Both visit every frame once per epoch in minibatches of the same sizes.

For each way, the cost of drawing the minibatches alone and of a whole PPO update (draw +
loss + backward + Adam), per batch of `--frames` frames and `--epochs` epochs: CPU seconds
of this process (robust to other jobs on the machine) and wall seconds. The two take turns
for `--rounds` rounds; each figure is the median.

  python benchmarks/ppo_minibatches.py [--scenario merge] [--agents 4] [--num-envs 8]
      [--frames 800] [--minibatch 256] [--epochs 4] [--rounds 7] [--out FILE]

Writes benchmarks/results/ppo_minibatches.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

HERE = Path(__file__).resolve().parent
DEFAULT_OUT = HERE / "results" / "ppo_minibatches.json"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", default="merge")
    p.add_argument("--agents", type=int, default=4)
    p.add_argument("--num-envs", type=int, default=8)
    p.add_argument("--frames", type=int, default=800, help="frames per batch (a multiple of --num-envs)")
    p.add_argument("--minibatch", type=int, default=256, help="frames per minibatch (algo.minibatch_size)")
    p.add_argument("--epochs", type=int, default=4)
    p.add_argument("--rounds", type=int, default=7)
    p.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = p.parse_args()

    import torch
    from torchrl.data import LazyTensorStorage, SamplerWithoutReplacement, TensorDictReplayBuffer

    import marl_drive
    from marl_drive.train import common
    from marl_drive.train.config import compose
    from marl_drive.train.ppo import networks_and_loss

    cfg = compose(
        [
            f"scenario={args.scenario}",
            f"env.n_agents={args.agents}",
            f"env.num_envs={args.num_envs}",
            f"algo.minibatch_size={args.minibatch}",
            f"algo.epochs={args.epochs}",
        ],
        algo="ppo",
    )
    common.setup_torch(cfg)
    actor, base, _, loss, optim = networks_and_loss(cfg)  # what marl_drive.train.ppo trains with

    env = marl_drive.make_torchrl_env(args.scenario, n_agents=args.agents, num_envs=args.num_envs, seed=0)
    try:
        with torch.no_grad():  # one real batch, as the collector gives it: (scenes, steps)
            batch = env.rollout(args.frames // args.num_envs, actor, break_when_any_done=False)
    finally:
        env.close()
    with torch.no_grad():
        base.value_estimator(batch, params=base.critic_network_params, target_params=base.target_critic_network_params)
    data = batch.reshape(-1).exclude("next")  # what the training script's minibatches index
    mb = args.minibatch

    def slicing(update: bool) -> None:  # marl_drive.train.ppo
        for _ in range(args.epochs):
            for idx in torch.randperm(data.numel()).split(mb):
                x = data[idx]
                if update:
                    optim.step(loss.total(loss(x)))

    def replay_buffer(update: bool) -> None:  # TorchRL's PPO examples
        buffer = TensorDictReplayBuffer(
            storage=LazyTensorStorage(data.numel()), sampler=SamplerWithoutReplacement(), batch_size=mb
        )
        buffer.extend(data)
        for _ in range(args.epochs):
            for x in buffer:
                if update:
                    optim.step(loss.total(loss(x)))

    import logging

    logging.getLogger("torchrl").setLevel(logging.WARNING)  # the storage announces each initialisation
    ways = {"slicing": slicing, "replay_buffer": replay_buffer}
    times = {(w, u, k): [] for w in ways for u in (False, True) for k in ("cpu", "wall")}
    for w in ways.values():  # warm-up
        w(False), w(True)
    for _ in range(args.rounds):
        for update in (False, True):
            for name, way in ways.items():
                c, t = time.process_time(), time.perf_counter()
                way(update)
                times[name, update, "cpu"].append(time.process_time() - c)
                times[name, update, "wall"].append(time.perf_counter() - t)

    rows = []
    print(
        f"{data.numel()} frames x {args.agents} egos, minibatches of {mb} frames, {args.epochs} epochs; "
        f"medians of {args.rounds} rounds, ms per batch"
    )
    print(f"{'way':<15}{'draw cpu':>10}{'draw wall':>11}{'update cpu':>12}{'update wall':>13}")
    for name in ways:
        med = {
            f"{'update' if u else 'draw'}_{k}_ms": 1e3 * statistics.median(times[name, u, k])
            for u in (False, True)
            for k in ("cpu", "wall")
        }
        rows.append({"way": name, **med})
        print(
            f"{name:<15}{med['draw_cpu_ms']:10.1f}{med['draw_wall_ms']:11.1f}{med['update_cpu_ms']:12.1f}"
            f"{med['update_wall_ms']:13.1f}"
        )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(
        json.dumps(
            {
                "machine": {
                    "platform": platform.platform(),
                    "cpus": os.cpu_count(),
                    "python": platform.python_version(),
                },
                "args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
                "rows": rows,
            },
            indent=2,
        )
    )
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

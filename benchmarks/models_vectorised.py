"""Per-ego networks, vectorised vs the old loop: forward+backward time per agent-step.

For N egos (16 by default) and each observation set (vector kinds only; every kind, with
its three CNNs) and each network (decentralised actor/critic, centralised MAPPO critic),
times one forward+backward pass of MultiAgentNet over a (batch, N, ...) minibatch with
  shared       one network for every ego (model.share_params=true)
  loop         one network per ego, the old nn.ModuleList evaluated in a Python loop
               (a copy of the old PerAgent is kept below)
  vectorised   one network per ego, the current PerAgent: stacked parameters, one call of the
               network on the (batch, N, ...) inputs, each Linear one batched matmul over the
               agents (on the CPU each Sequential of convolutions runs agent by agent)
  grouped      (images) vectorised with every Conv2d ONE grouped convolution over the
               agents (what PerAgent does off the CPU)
  vmap         the stacked parameters under torch.vmap(torch.func.functional_call) (PerAgent's
               method="vmap", used for modules with other parameterised layers)
and reports microseconds per agent-step and the ratio to shared (the target: vectorised
within 1.2x of shared at N=16). Also a forward-only pass (no gradients) at a rollout-sized
batch. Each variant's time is its fastest round, the variants taking turns, so that other
load on the machine counts as little as it can; run it on an otherwise idle machine.

  python benchmarks/models_vectorised.py [--agents 16] [--batch 256] [--image-batch 32]
      [--rollout-batch 4] [--obs vector image] [--threads 1] [--repeats 20] [--out FILE]
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import json
import os
import platform
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import torch  # noqa: E402
from torch import nn  # noqa: E402


class LoopPerAgent(nn.Module):
    """The old PerAgent (before the networks were stacked): one module per ego, a Python loop."""

    def __init__(self, make, n_agents, share_params, event_dims, method="auto"):
        super().__init__()
        self.n_agents, self.share_params = n_agents, share_params
        self.event_dims = tuple(event_dims)
        if share_params:
            self.net = make()
        else:
            first = make()
            self.nets = nn.ModuleList([first] + [_reinit(copy.deepcopy(first)) for _ in range(n_agents - 1)])

    def forward(self, *inputs):
        if self.share_params:
            return self.net(*inputs)
        outs = [
            net(*(x.select(x.ndim - 1 - d, i) for x, d in zip(inputs, self.event_dims, strict=True)))
            for i, net in enumerate(self.nets)
        ]
        return torch.stack(outs, -2)


def _reinit(module):
    for m in module.modules():
        if hasattr(m, "reset_parameters") and m is not module:
            m.reset_parameters()
    return module


@contextlib.contextmanager
def loop_per_agent():
    """MultiAgentNet built with the old PerAgent."""
    from marl_drive.models import multiagent

    saved = multiagent.PerAgent
    multiagent.PerAgent = LoopPerAgent
    try:
        yield
    finally:
        multiagent.PerAgent = saved


def build(leaves, n_agents, variant, centralised, hidden, depth, n_out=4):
    from marl_drive.models import MultiAgentNet

    kwargs = dict(share_params=variant == "shared", centralised=centralised, hidden=hidden, depth=depth)
    if variant == "vmap":
        kwargs["method"] = "vmap"
    with loop_per_agent() if variant == "loop" else contextlib.nullcontext():
        net = MultiAgentNet(leaves, n_out, n_agents, **kwargs)
    if variant == "grouped":
        for m in net.modules():
            if hasattr(m, "grouped"):  # stacked convolutions and Sequentials of them
                m.grouped = True
    return net


def inputs_for(leaves, batch, n_agents):
    out = []
    for leaf in leaves:
        shape = (batch, n_agents, *leaf.shape)
        if leaf.dtype.is_floating_point:
            out.append(torch.randn(shape, dtype=leaf.dtype))
        else:
            out.append(torch.randint(0, int(leaf.high) + 1 if leaf.is_image else 2, shape, dtype=leaf.dtype))
    return out


def time_interleaved(fns: dict, rounds: int, warmup: int = 3) -> dict:
    """Seconds per call of each function: the variants take turns, round after round, and
    each gets its fastest round (other load on the machine only ever adds time)."""
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    times = {name: [] for name in fns}
    for _ in range(rounds):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t0)
    return {name: min(ts) for name, ts in times.items()}


VARIANTS = {
    "vector": ("shared", "loop", "vectorised", "vmap"),
    "image": ("shared", "loop", "vectorised", "grouped", "vmap"),
}


def train_step(net, xs):
    def step():
        net.zero_grad(set_to_none=True)
        net(*xs).square().mean().backward()

    return step


def rollout(net, xs):
    def step():
        with torch.no_grad():
            net(*xs)

    return step


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--agents", type=int, default=16)
    parser.add_argument("--obs", nargs="+", default=["vector", "image"], choices=["vector", "image"])
    parser.add_argument("--batch", type=int, default=256, help="env steps per minibatch, vector observations")
    parser.add_argument("--image-batch", type=int, default=32, help="env steps per minibatch with images")
    parser.add_argument("--rollout-batch", type=int, default=4, help="env steps (scenes) of a forward-only call")
    parser.add_argument("--hidden", type=int, default=128)
    parser.add_argument("--depth", type=int, default=2)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=20, help="rounds of each timing (x5 for rollout)")
    parser.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "models_vectorised.json"))
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)

    import marl_drive
    from marl_drive.envs import OBSERVATION_KINDS
    from marl_drive.models import observation_inputs

    n = args.agents
    obs_sets = {k: v for k, v in {"vector": None, "image": OBSERVATION_KINDS}.items() if k in args.obs}
    rows = []
    header = (
        f"{'obs':>6} {'net':>13} {'variant':>10} {'batch':>5} {'fwd+bwd us/agent-step':>22} {'x shared':>8} "
        f"{'fwd us/agent-step (rollout)':>27} {'x shared':>8}"
    )
    print(f"N={n} egos, {args.threads} thread(s), hidden={args.hidden}, depth={args.depth}, torch {torch.__version__}")
    print(header)
    for obs_name, kinds in obs_sets.items():
        env = marl_drive.make_torchrl_env(
            "merge", n_agents=n, action="lane", seed=0, **({} if kinds is None else {"observations": kinds})
        )
        _, leaves = observation_inputs(env)
        env.close()
        batch = args.batch if kinds is None else args.image_batch
        xs = inputs_for(leaves, batch, n)
        small = [x[: args.rollout_batch] for x in xs]
        for centralised in (False, True):
            nets = {v: build(leaves, n, v, centralised, args.hidden, args.depth) for v in VARIANTS[obs_name]}
            train = time_interleaved({v: train_step(net, xs) for v, net in nets.items()}, args.repeats)
            roll = time_interleaved({v: rollout(net, small) for v, net in nets.items()}, 5 * args.repeats)
            for variant, net in nets.items():
                t_train, t_roll = train[variant] / (batch * n), roll[variant] / (args.rollout_batch * n)
                row = {
                    "obs": obs_name,
                    "net": "centralised" if centralised else "decentralised",
                    "variant": variant,
                    "n_agents": n,
                    "batch": batch,
                    "rollout_batch": args.rollout_batch,
                    "params": sum(p.numel() for p in net.parameters()),
                    "train_us_per_agent_step": 1e6 * t_train,
                    "train_vs_shared": train[variant] / train["shared"],
                    "rollout_us_per_agent_step": 1e6 * t_roll,
                    "rollout_vs_shared": roll[variant] / roll["shared"],
                }
                rows.append(row)
                print(
                    f"{obs_name:>6} {row['net']:>13} {variant:>10} {batch:>5} "
                    f"{row['train_us_per_agent_step']:>22.2f} "
                    f"{row['train_vs_shared']:>8.2f} {row['rollout_us_per_agent_step']:>27.2f} "
                    f"{row['rollout_vs_shared']:>8.2f}",
                    flush=True,
                )
    out = {
        "benchmark": "models_vectorised",
        "torch": torch.__version__,
        "threads": args.threads,
        "platform": platform.platform(),
        "processor": platform.processor(),
        "cpu_count": os.cpu_count(),
        "hidden": args.hidden,
        "depth": args.depth,
        "rows": rows,
    }
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(out, f, indent=2)
    print(f"written: {args.out}")


if __name__ == "__main__":
    main()

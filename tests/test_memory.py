"""Resets reload SUMO in place: a thousand of them in one process keep the memory flat."""

from __future__ import annotations

from conftest import KEEP_LANE

TOLERANCE_MB = 20.0


def rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0  # kB
    raise RuntimeError("no VmRSS in /proc/self/status")


def test_thousand_resets_keep_rss_flat(make):
    env = make("loop", n_agents=4, seed=0)
    sim = env.core.sim
    figures = {}
    for k in range(1, 1001):
        env.reset()  # a new seed each time, drawn from the env's seed sequence
        env.step({a: KEEP_LANE for a in env.agents})
        if k in (1, 100, 500, 1000):
            figures[k] = rss_mb()
    assert env.core.sim is sim
    print(
        "VmRSS after n resets (MB): "
        + ", ".join(f"{k}: {v:.1f}" for k, v in figures.items())
        + f"; growth 100 -> 1000: {figures[1000] - figures[100]:+.1f} MB"
    )
    assert figures[1000] - figures[100] < TOLERANCE_MB, figures

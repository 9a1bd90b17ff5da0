"""Evaluation statistics: rates and means per ego and overall, with bootstrap and Wilson
confidence intervals."""

from __future__ import annotations

import numpy as np

from .rollouts import SOCIAL_COUNTS

METRICS = ("success", "collision", "off_road", "mean_speed", "route_progress", "route_completion", "return")
CI_METHOD = "percentile bootstrap over episodes (episode = mean over its egos), 95 %, 2000 resamples"


def summarise(results: list[dict], resamples: int = 2000) -> dict:
    """Per ego and overall: success, collision and off-road rates, mean speed, route
    progress and completion, return; overall also with a 95 % confidence interval: a
    percentile bootstrap over episodes (pooled over seeds), each episode's value the mean
    over its egos (egos of one episode are not independent, episodes are)."""
    n = len(results[0]["agents"])
    per_agent = {}
    for i in range(n):
        rows = [r["agents"][i] for r in results]
        per_agent[f"ego_{i}"] = {k: _mean([row.get(k) for row in rows]) for k in METRICS}
    overall, ci = {}, {}
    rng = np.random.default_rng(0)
    picks = rng.integers(len(results), size=(resamples, len(results)))
    for k in METRICS:
        per_episode = np.array([_mean([a.get(k) for a in r["agents"]]) for r in results], float)
        ok = np.isfinite(per_episode)
        overall[k] = float(per_episode[ok].mean()) if ok.any() else None
        if ok.all():
            means = per_episode[picks].mean(axis=1)
            ci[k] = [float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))]
        else:
            ci[k] = None
    wilson = {}  # rates over every ego-episode: never degenerate at 0 or 1, but treats egos as independent
    for k in ("success", "collision", "off_road"):
        flags = [bool(a[k]) for r in results for a in r["agents"]]
        wilson[k] = wilson_interval(sum(flags), len(flags))
    out = {
        "episodes": len(results),
        "per_agent": per_agent,
        "overall": overall,
        "ci95": ci,
        "ci_method": CI_METHOD,
        "wilson95": wilson,
    }
    social = [r["social"] for r in results if "social" in r]
    if social:  # totals over the episodes; max_driven is the most at once in any episode
        out["social"] = {k: (max if k == "max_driven" else sum)(s.get(k, 0) for s in social) for k in SOCIAL_COUNTS}
    return out


def wilson_interval(successes: int, trials: int, z: float = 1.96) -> list[float]:
    """The Wilson score interval of a binomial rate (95 % by default)."""
    p, n = successes / trials, trials
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return [float(max(0.0, centre - half)), float(min(1.0, centre + half))]


def _mean(values) -> float | None:
    values = [float(v) for v in values if v is not None]
    return float(np.mean(values)) if values else None  # None: no value (JSON null)


# Student's t distribution, two-sided 95 %: the 0.975 quantile for 1 to 30 degrees of freedom
T975 = (
    12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228,
    2.201, 2.179, 2.160, 2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086,
    2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042,
)  # fmt: skip


def t975(df: int) -> float:
    """The 0.975 quantile of Student's t with `df` degrees of freedom: the table up to 30,
    above it the Cornish-Fisher expansion around the normal quantile (error below 1e-4)."""
    if df <= len(T975):
        return T975[df - 1]
    z = 1.959964
    return z + (z**3 + z) / (4 * df) + (5 * z**5 + 16 * z**3 + 3 * z) / (96 * df**2)


def t_half_width(values) -> float | None:
    """Half-width of the 95 % Student-t interval of the mean of `values` (e.g. one result per
    training seed); None for fewer than two values."""
    x = np.asarray([float(v) for v in values], float)
    if len(x) < 2:
        return None
    return float(t975(len(x) - 1) * x.std(ddof=1) / np.sqrt(len(x)))

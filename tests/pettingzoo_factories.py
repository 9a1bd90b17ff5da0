"""PettingZoo env factories the interop tests hand to `marl-drive train env.factory=...`
(importable in collection workers: the tests put this folder on PYTHONPATH)."""

from __future__ import annotations

from pettingzoo.utils import BaseParallelWrapper

import marl_drive


def wrapped_driving_env(**kwargs):
    """marl_drive's PettingZoo env behind PettingZoo's own wrapper class: to marl_drive's
    trainers any third-party ParallelEnv (the generic path), whose agents leave one by one."""
    return BaseParallelWrapper(marl_drive.make_env(**kwargs))


def two_kinds_of_agents():
    """A real MPE2 env whose agents have different spaces (adversary and good agents)."""
    from mpe2 import simple_adversary_v3

    return simple_adversary_v3.parallel_env()

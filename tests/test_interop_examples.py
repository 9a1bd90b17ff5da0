"""The interoperability examples of docs/interop.md run as written and do what the page says
(each block marked `<!-- example: NAME -->` is executed in a fresh namespace)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

PAGE = Path(__file__).resolve().parents[1] / "docs" / "interop.md"


def example(name: str) -> str:
    found = re.search(rf"<!-- example: {name} -->\s*```python\n(.*?)```", PAGE.read_text(), re.S)
    assert found, f"docs/interop.md has no example block {name!r}"
    return found.group(1)


def test_sb3_example_runs():
    pytest.importorskip("stable_baselines3")
    namespace: dict = {}
    exec(compile(example("sb3"), "docs/interop.md:sb3", "exec"), namespace)
    assert namespace["rewards"].shape == (8,) and namespace["model"].num_timesteps >= 1024


def test_pettingzoo_example_runs():
    pytest.importorskip("mpe2")
    namespace: dict = {}
    exec(compile(example("pettingzoo"), "docs/interop.md:pettingzoo", "exec"), namespace)
    td = namespace["td"]
    assert td["agents", "observation", "obs"].shape == (25, 3, 18) and td["next", "done"][-1].all()


@pytest.mark.slow
@pytest.mark.ray
def test_rllib_example_runs():
    pytest.importorskip("ray.rllib")
    import ray

    if ray.is_initialized():
        pytest.skip("the example starts its own Ray instance")
    namespace: dict = {}
    exec(compile(example("rllib"), "docs/interop.md:rllib", "exec"), namespace)
    result = namespace["result"]
    assert result["env_runners"]["num_env_steps_sampled"] >= 400 and not ray.is_initialized()

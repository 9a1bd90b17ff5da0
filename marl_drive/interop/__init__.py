"""Other libraries' environment APIs on the driving core's arrays: a Stable-Baselines3
`VecEnv` (`sb3_vec_env`) and an RLlib `MultiAgentEnv` (`rllib_env`). Each loads its library
only when asked for (neither is a dependency of marl_drive: `pip install marl_drive[sb3]`,
`marl_drive[rllib]`)."""

from __future__ import annotations

__all__ = ["DrivingVecEnv", "sb3_vec_env", "DrivingMultiAgentEnv", "rllib_env"]

# public name -> (module here, also the name of its pyproject extra; the package it needs)
_WHERE = {
    "DrivingVecEnv": ("sb3", "stable-baselines3"),
    "sb3_vec_env": ("sb3", "stable-baselines3"),
    "DrivingMultiAgentEnv": ("rllib", "ray[rllib]"),
    "rllib_env": ("rllib", "ray[rllib]"),
}


def __getattr__(name):
    if name not in _WHERE:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    module, package = _WHERE[name]
    import importlib

    try:
        mod = importlib.import_module(f"{__name__}.{module}")
    except ModuleNotFoundError as exc:
        if exc.name and exc.name.split(".")[0] in ("stable_baselines3", "ray"):
            raise ImportError(
                f"marl_drive.interop.{name} needs {package} ({exc}); install it with "
                f"pip install 'marl_drive[{module}]' (or pip install '{package}')"
            ) from None
        raise
    return getattr(mod, name)

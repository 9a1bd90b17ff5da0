"""The social agent zoo: versioned, batched driving agents (scripted or trained) by name.

    agent = marl_drive.zoo.make("keep_lane-v0", env=env)   # or action="continuous", dt=0.1, ...
    actions = agent.act(obs)   # obs: kind -> (k, ...) arrays for k vehicles; one call for all

`names()` lists the built-ins (random-v0, keep_lane-v0, sumo-v0), agents registered with
`@register(...)`, agents of installed packages (entry point group `marl_drive.zoo`) and
frozen trained agents in the zoo folder (`marl-drive zoo add CHECKPOINT NAME`).
"""

from .agent import EnvInterface, ZooAgent, batch_size, core_of, stack_observations
from .registry import ENTRY_POINT_GROUP, AgentSpec, info, make, names, register, zoo_dir

__all__ = [
    "ENTRY_POINT_GROUP",
    "AgentSpec",
    "EnvInterface",
    "ZooAgent",
    "batch_size",
    "core_of",
    "info",
    "make",
    "names",
    "register",
    "stack_observations",
    "zoo_dir",
]

"""Networks for the `agents` group: per-kind encoders, shared or per-ego parameters, critics."""

from .encoders import Leaf, ObservationEncoder
from .multiagent import MultiAgentNet, PerAgent
from .policies import (
    CategoricalSampler,
    ModelConfig,
    ToEnvBox,
    actor_action_key,
    collection_policy,
    env_policy,
    epsilon_greedy,
    greedy_q_policy,
    is_discrete,
    observation_inputs,
    q_network,
    state_value_critic,
    stochastic_actor,
)

__all__ = [
    "CategoricalSampler",
    "Leaf",
    "ModelConfig",
    "ToEnvBox",
    "actor_action_key",
    "collection_policy",
    "env_policy",
    "MultiAgentNet",
    "ObservationEncoder",
    "PerAgent",
    "epsilon_greedy",
    "greedy_q_policy",
    "is_discrete",
    "observation_inputs",
    "q_network",
    "state_value_critic",
    "stochastic_actor",
]

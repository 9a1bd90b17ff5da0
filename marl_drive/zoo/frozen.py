"""Frozen zoo agents: a trained checkpoint's policy network as a self-contained file.

`freeze(checkpoint, name)` (`marl-drive zoo add CHECKPOINT NAME`) rebuilds the checkpoint's
deterministic policy the way `marl-drive eval` does, keeps the one network that maps one
vehicle's observation to its action (for per-ego networks: the chosen ego's copy) and
writes `<zoo folder>/NAME.pt`: the weights and the interface the network needs (action
type and bounds, observation inputs with their shapes and dtypes, the model settings, the
env it was trained in). Loading needs neither the training config nor Hydra, only
`marl_drive.models` to rebuild the network, and runs on CPU (`torch.load(weights_only=True)`:
a zoo file cannot run code).

Actions are the deterministic ones `marl-drive eval` takes: argmax of the logits or of the
Q values for lane actions, the TanhNormal's deterministic sample for continuous ones.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from ..constants import OBSERVATION_KINDS
from . import registry
from .agent import EnvInterface, ZooAgent, batch_size
from .registry import AgentSpec, check_name, zoo_dir

FORMAT = "marl_drive.zoo.frozen/1"
POLICY_KINDS = ("categorical", "greedy_q", "tanh_normal")


# -- writing ---------------------------------------------------------------------------
def freeze(
    checkpoint, name: str, *, agent: str | None = None, description: str | None = None, folder=None, force: bool = False
) -> Path:
    """Write the zoo agent `name` from a marl_drive training checkpoint (a .pt file or a run
    folder: its latest); returns the file. `agent` ("ego_1") picks the network of one ego
    when the checkpoint has one per ego."""
    import torch

    from ..models import MultiAgentNet, observation_inputs
    from ..models.policies import action_spec, actor_box, is_discrete
    from ..train import common
    from .agent import interface_of

    check_name(name, "zoo agent name")
    registry._load_builtins()
    registered = registry._SPECS
    if name in registered or name in registry._entry_points():
        source = registered[name].source if name in registered else "an entry point"
        raise ValueError(f"zoo agent name {name!r} is taken ({source}); choose another name or version")
    folder = Path(folder) if folder is not None else zoo_dir()
    path = folder / f"{name}.pt"
    if path.exists() and not force:
        raise ValueError(f"{path} exists; pass --force (force=True) to replace it, or pick another version")
    try:
        state = common.load_checkpoint(checkpoint)
    except (FileNotFoundError, ValueError):
        raise
    except Exception as exc:  # not a torch file at all
        raise ValueError(f"{checkpoint} is not a marl_drive checkpoint ({type(exc).__name__}: {exc})") from exc
    if "networks" not in state or "algo" not in state:
        raise ValueError(
            f"{state['path']} holds no policy networks (keys {sorted(state)}); give a checkpoint "
            "written by marl-drive train"
        )
    cfg = state["config"]
    env = common.spec_env(_omega(cfg))  # specs only: SUMO does not start
    try:
        policy = common.eval_policy(state, env)
        keys, leaves = observation_inputs(env)
        spec = action_spec(env)
        discrete = is_discrete(env)
        box = None if discrete else actor_box(env, common.model_config(_omega(cfg)))
        _, trained_in = interface_of(env)
        n_agents = env.n_agents
    finally:
        env.close()
    nets = [m for m in policy.modules() if isinstance(m, MultiAgentNet)]
    if len(nets) != 1:
        raise ValueError(
            f"{state['path']}: expected one policy network in the {state['algo']} policy, found {len(nets)}"
        )
    net = nets[0]
    if net.centralised:
        raise ValueError(
            f"{state['path']}: a centralised policy reads every ego's observation; a zoo agent "
            "drives each vehicle from its own"
        )
    weights = _one_vehicle_weights(net, agent, n_agents, state["path"])
    low = high = env_low = env_high = None
    if state["algo"] == "dqn":
        kind = "greedy_q"
    elif discrete:
        kind = "categorical"
    else:
        kind = "tanh_normal"
        env_low, env_high = spec.space.low[0].tolist(), spec.space.high[0].tolist()
        low, high = (env_low, env_high) if box is None else (box[0].tolist(), box[1].tolist())
    model = cfg["model"]
    payload = {
        "format": FORMAT,
        "name": name,
        "description": description
        or (
            f"{state['algo']} on {cfg['scenario']['name']}, "
            f"{state['counters']['frames']} frames ({Path(state['path']).name})"
        ),
        "action": cfg["env"]["action"],
        "inputs": [
            {
                "key": list(k[2:]),
                "shape": list(leaf.shape),
                "dtype": str(leaf.dtype).removeprefix("torch."),
                "high": float(leaf.high),
            }
            for k, leaf in zip(keys, leaves, strict=True)
        ],
        "policy": kind,
        # nn.Module's __getattr__ types submodules as Tensor | Module; both are Sequentials
        "n_out": int((net.head.net if net.head.share_params else net.head.nets[0])[-1].out_features),  # type: ignore[index]
        "model": {
            "hidden": int(model["hidden"]),
            "depth": int(model["depth"]),
            "cnn_channels": int(model["cnn_channels"]),
        },
        "action_low": low,  # the actor's box
        "action_high": high,
        "env_action_low": env_low,  # the env's, which its draws are clamped to
        "env_action_high": env_high,
        "trained_in": {
            k: float(getattr(trained_in, k)) for k in ("dt", "wheelbase", "max_steering", "max_steering_rate")
        },
        "weights": {k: v.detach().cpu().clone() for k, v in weights.items()},
        "source": {
            "checkpoint": str(state["path"]),
            "algo": state["algo"],
            "frames": int(state["counters"]["frames"]),
            "scenario": str(cfg["scenario"]["name"]),
            "n_agents": int(n_agents),
            "agent": agent,
            "git": _git_revision(state["path"]),
        },
    }
    FrozenAgent(payload, payload["action"], EnvInterface())  # the file must load before it is written
    folder.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".pt.tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)
    return path


def _omega(cfg: dict):
    from omegaconf import OmegaConf

    return OmegaConf.create(cfg)


def _git_revision(checkpoint: str) -> str | None:
    """The training run's git revision, from provenance.json in its run folder."""
    import json

    provenance = Path(checkpoint).resolve().parent.parent / "provenance.json"
    try:
        return json.loads(provenance.read_text())["git"]["revision"]
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _one_vehicle_weights(net, agent: str | None, n_agents: int, where: str) -> dict:
    """The state dict of a one-vehicle network (shared layout: encoder.net.*, head.net.*)."""
    valid = [f"ego_{i}" for i in range(n_agents)]
    if agent is not None and agent not in valid:
        raise ValueError(f"agent={agent!r}: the checkpoint {where} has the egos {valid}")
    if net.encoder.share_params:
        return net.state_dict()
    if agent is None:
        raise ValueError(
            f"{where} has one network per ego (model.share_params=false); choose one with "
            f"--agent (agent=), one of {valid}"
        )
    return net.agent_state_dict(valid.index(agent))  # the stacked weights' slice of that ego


# -- reading ----------------------------------------------------------------------------
@lru_cache(maxsize=32)
def _load(path: str, mtime_ns: int) -> dict:
    import torch

    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise ValueError(f"{path} is not a readable zoo agent file ({type(exc).__name__}: {exc})") from exc
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise ValueError(
            f"{path} is not a frozen zoo agent (expected format {FORMAT!r}); "
            "write one with marl-drive zoo add CHECKPOINT NAME"
        )
    return payload


def load_payload(path) -> dict:
    path = Path(path)
    return _load(str(path), path.stat().st_mtime_ns)


def frozen_spec(path) -> AgentSpec:
    payload = load_payload(path)
    name = Path(path).stem
    kinds = tuple(sorted({i["key"][0] for i in payload["inputs"]}, key=OBSERVATION_KINDS.index))
    return AgentSpec(
        name,
        (payload["action"],),
        {payload["action"]: kinds},
        payload["description"],
        lambda action, interface: FrozenAgent(payload, action, interface, name=name),
        f"file {path}",
    )


class FrozenAgent(ZooAgent):
    """A trained network driving a batch of vehicles (deterministic actions)."""

    def __init__(self, payload: Mapping, action: str, interface: EnvInterface, name: str | None = None):
        import torch

        from ..models import Leaf, MultiAgentNet

        super().__init__(action, interface)
        self.name = name or payload["name"]
        self.payload = payload
        self.inputs = [(tuple(i["key"]), tuple(i["shape"]), np.dtype(i["dtype"])) for i in payload["inputs"]]
        leaves = [Leaf(tuple(i["shape"]), getattr(torch, i["dtype"]), float(i["high"])) for i in payload["inputs"]]
        m = payload["model"]
        self.net = MultiAgentNet(
            leaves,
            int(payload["n_out"]),
            1,
            share_params=True,
            hidden=m["hidden"],
            depth=m["depth"],
            cnn_channels=m["cnn_channels"],
        )
        self.net.load_state_dict(payload["weights"])
        self.net.eval()
        self.kind = payload["policy"]
        if self.kind not in POLICY_KINDS:
            raise ValueError(f"zoo agent {self.name!r}: unknown policy kind {self.kind!r}; valid {POLICY_KINDS}")
        if self.kind == "tanh_normal":
            self.low = torch.tensor(payload["action_low"], dtype=torch.float32)
            self.high = torch.tensor(payload["action_high"], dtype=torch.float32)
            # files written before actors had boxes of their own hold the env's box only
            self.env_low = torch.tensor(payload.get("env_action_low") or payload["action_low"], dtype=torch.float32)
            self.env_high = torch.tensor(payload.get("env_action_high") or payload["action_high"], dtype=torch.float32)
        self._check_interface(interface)

    def _check_interface(self, interface: EnvInterface) -> None:
        if self.action == "actuator_dynamic":
            rate = float((self.payload.get("env_action_high") or self.payload["action_high"])[2])
            if not np.isclose(rate, interface.max_steering_rate, rtol=1e-6):
                raise ValueError(
                    f"zoo agent {self.name!r} was trained with max_steering_rate={rate}; this env "
                    f"has {interface.max_steering_rate}: set max_steering_rate={rate}"
                )
        space = interface.observation_space
        if space is None:
            return
        for key, shape, _ in self.inputs:
            sub: Any = space
            for part in key:
                sub = sub.spaces.get(part) if hasattr(sub, "spaces") else None
                if sub is None:
                    break
            if sub is not None and tuple(sub.shape) != shape:
                raise ValueError(
                    f"zoo agent {self.name!r} reads {'/'.join(key)} of shape {shape}; this env gives "
                    f"{tuple(sub.shape)} (check the neighbors= / waypoints= / junction_foes= / image size settings)"
                )

    def act(self, obs: Mapping) -> np.ndarray:
        import torch
        from torch import distributions as D

        k = batch_size(obs)
        tensors = []
        for key, shape, dtype in self.inputs:
            value: Any = obs
            try:
                for part in key:
                    value = value[part]
            except (KeyError, TypeError):
                raise ValueError(
                    f"zoo agent {self.name!r} reads the observation {'/'.join(key)}, which obs "
                    f"lacks (it has {sorted(obs)})"
                ) from None
            value = np.asarray(value)
            if value.shape != (k,) + shape:
                raise ValueError(
                    f"zoo agent {self.name!r}: observation {'/'.join(key)} has shape {value.shape}, "
                    f"expected {(k,) + shape} (k vehicles)"
                )
            tensors.append(torch.from_numpy(np.ascontiguousarray(value, dtype=dtype)))
        with torch.no_grad():
            out = self.net(*tensors)  # (k, n_out)
            if self.kind == "greedy_q":
                return out.argmax(-1).numpy()
            if self.kind == "categorical":
                return D.Categorical(logits=out).mode.numpy()
            from tensordict.nn import NormalParamExtractor
            from torchrl.modules import TanhNormal

            loc, scale = NormalParamExtractor()(out)
            action = TanhNormal(loc, scale, low=self.low, high=self.high).deterministic_sample
            action = torch.minimum(torch.maximum(action, self.env_low), self.env_high)
            return action.numpy().astype(np.float32)


def describe_inputs(payload: Mapping) -> str:
    return ", ".join(f"{'/'.join(i['key'])} {tuple(i['shape'])}" for i in payload["inputs"])

"""The zoo registry: versioned agent names -> factories.

Agents come from four places, looked up in this order:
  1. the built-ins (marl_drive.zoo.builtin),
  2. factories decorated with `@register(...)` (imported by the user),
  3. the Python entry point group `marl_drive.zoo` of installed packages: the entry point's
     name is the agent name, its object a factory decorated with `@register` (loading it
     registers it), so a package adds agents without editing marl_drive,
  4. frozen agents `NAME.pt` in the zoo folder (`marl-drive zoo add`; `$MARL_DRIVE_ZOO`).
`make("pkg.module:name-vN")` imports `pkg.module` first (its `@register`s run).

A factory is called as `factory(action=..., interface=EnvInterface)` and returns an agent
(see `marl_drive.zoo.agent`).
"""

from __future__ import annotations

import difflib
import importlib
import os
import re
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path

from ..constants import ACTION_TYPES, OBSERVATION_KINDS
from .agent import EnvInterface, interface_of, make_interface

ENTRY_POINT_GROUP = "marl_drive.zoo"
NAME_PATTERN = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.]*(-[A-Za-z0-9_.]+)*-v[0-9]+$")


@dataclass(frozen=True)
class AgentSpec:
    """One registered agent: what it emits, what it reads (per action type), where it is from."""

    name: str
    actions: tuple[str, ...]
    observations: Mapping[str, tuple[str, ...]]  # action type -> observation kinds act() reads
    description: str
    factory: Callable
    source: str  # "built-in", "module pkg.mod", "entry point pkg.mod:obj", "file /path/NAME.pt"


_SPECS: dict[str, AgentSpec] = {}


def zoo_dir() -> Path:
    """Where frozen agents live: $MARL_DRIVE_ZOO, else $XDG_DATA_HOME/marl_drive/zoo
    (~/.local/share/marl_drive/zoo)."""
    if os.environ.get("MARL_DRIVE_ZOO"):
        return Path(os.environ["MARL_DRIVE_ZOO"]).expanduser()
    data = os.environ.get("XDG_DATA_HOME") or Path.home() / ".local" / "share"
    return Path(data) / "marl_drive" / "zoo"


def check_name(name: str, where: str = "agent name") -> str:
    if not isinstance(name, str) or not NAME_PATTERN.match(name):
        base = name.rsplit("-v", 1)[0] if isinstance(name, str) else name
        raise ValueError(
            f"{where} {name!r} has no version: zoo names end in -vN, e.g. {base}-v0 (letters, digits, '_', '.', '-')"
        )
    return name


def _observations_per_action(observations, actions: tuple[str, ...], name: str) -> dict:
    if isinstance(observations, str):
        observations = (observations,)
    if not isinstance(observations, Mapping):
        observations = {a: observations for a in actions}
    extra = sorted(set(observations) - set(actions))
    missing = [a for a in actions if a not in observations]
    if extra or missing:
        raise ValueError(
            f"register({name!r}): observations per action type must name exactly its actions "
            f"{list(actions)}; extra {extra}, missing {missing}"
        )
    out = {}
    for action in actions:
        kinds = observations[action]
        kinds = (kinds,) if isinstance(kinds, str) else tuple(kinds)
        bad = [k for k in kinds if k not in OBSERVATION_KINDS]
        if bad:
            raise ValueError(f"register({name!r}): unknown observation kind(s) {bad}; valid: {list(OBSERVATION_KINDS)}")
        out[action] = kinds
    return out


def _spec(name, actions, observations, description, factory, source) -> AgentSpec:
    check_name(name)
    actions = (actions,) if isinstance(actions, str) else tuple(actions)
    bad = [a for a in actions if a not in ACTION_TYPES]
    if bad or not actions:
        raise ValueError(
            f"register({name!r}): actions={list(actions)}: unknown action type(s) {bad}; "
            f"give one or more of {list(ACTION_TYPES)}"
        )
    if not callable(factory):
        raise ValueError(
            f"register({name!r}): {factory!r} is not callable; decorate a factory "
            "function(action, interface) or an agent class"
        )
    return AgentSpec(
        name, actions, _observations_per_action(observations, actions, name), str(description), factory, source
    )


def register(name: str, *, actions: Sequence[str], observations=(), description: str = ""):
    """Decorator: register `factory(action, interface) -> agent` (a function or an agent class)
    as the zoo agent `name` ("my_agent-v0").

    actions: the action types it can emit (from ACTION_TYPES). observations: the kinds its
    act() reads (from OBSERVATION_KINDS), one tuple for every action type or a dict per type.
    """

    def decorate(factory):
        module = getattr(factory, "__module__", "?")
        source = "built-in" if module == "marl_drive.zoo.builtin" else f"module {module}"
        spec = _spec(name, actions, observations, description, factory, source)
        old = _SPECS.get(name)
        if old is not None and _qualname(old.factory) != _qualname(factory):
            raise ValueError(
                f"zoo agent {name!r} is already registered ({old.source}: {_qualname(old.factory)}); "
                f"give yours another name or version, e.g. {_next_version(name)!r}"
            )
        _SPECS[name] = spec  # the same factory again (a re-imported module): replaced
        return factory

    return decorate


def _qualname(obj) -> str:
    return f"{getattr(obj, '__module__', '?')}.{getattr(obj, '__qualname__', repr(obj))}"


def _next_version(name: str) -> str:
    base, version = name.rsplit("-v", 1)
    return f"{base}-v{int(version) + 1}" if version.isdigit() else f"{name}-v1"


def _entry_points() -> dict:
    return {ep.name: ep for ep in metadata.entry_points(group=ENTRY_POINT_GROUP)}


def _zoo_files() -> dict[str, Path]:
    folder = zoo_dir()
    if not folder.is_dir():
        return {}
    return {p.stem: p for p in sorted(folder.glob("*.pt")) if NAME_PATTERN.match(p.stem)}


def names() -> list[str]:
    """Every agent name: built-in, registered, installed entry points and frozen agents."""
    _load_builtins()
    found = set(_SPECS)
    for name in _entry_points():
        if NAME_PATTERN.match(name):
            found.add(name)
        else:
            warnings.warn(
                f"entry point {name!r} in group {ENTRY_POINT_GROUP!r} is not a versioned zoo name (name-vN); ignored",
                stacklevel=2,
            )
    return sorted(found | set(_zoo_files()))


def info(name: str) -> AgentSpec:
    """The spec of agent `name` (loads its entry point or reads its frozen file)."""
    _load_builtins()
    if not isinstance(name, str):
        raise ValueError(f"zoo agent name {name!r} is not a string; registered: {names()}")
    if ":" in name:  # "pkg.module:name-vN": import the module, its @register decorators run
        module, name = name.rsplit(":", 1)
        try:
            importlib.import_module(module)
        except ImportError as exc:
            raise ValueError(f"zoo agent '{module}:{name}': cannot import {module!r} ({exc})") from exc
    if name in _SPECS:
        return _SPECS[name]
    if not NAME_PATTERN.match(name):
        versions = [n for n in names() if n.rsplit("-v", 1)[0] == name]
        hint = f"; did you mean {versions[-1]!r}?" if versions else f"; registered: {names()}"
        raise ValueError(f"zoo agent name {name!r} has no version (name-vN){hint}")
    entry = _entry_points().get(name)
    if entry is not None:
        try:
            loaded = entry.load()
        except Exception as exc:
            raise ValueError(
                f"zoo agent {name!r}: loading entry point {entry.value!r} "
                f"(group {ENTRY_POINT_GROUP!r}) failed: {type(exc).__name__}: {exc}"
            ) from exc
        if name not in _SPECS:
            raise ValueError(
                f"zoo agent {name!r}: entry point {entry.value!r} loaded {loaded!r}, which did not "
                f"register {name!r}; decorate its factory with "
                f"@marl_drive.zoo.register({name!r}, actions=..., observations=...)"
            )
        spec = _SPECS[name]
        _SPECS[name] = AgentSpec(**{**spec.__dict__, "source": f"entry point {entry.value}"})
        return _SPECS[name]
    path = _zoo_files().get(name)
    if path is not None:
        from .frozen import frozen_spec

        return frozen_spec(path)
    known = names()
    close = difflib.get_close_matches(name, known, n=3, cutoff=0.6)
    hint = f" (did you mean {' or '.join(map(repr, close))}?)" if close else ""
    raise ValueError(
        f"unknown zoo agent {name!r}{hint}; registered: {known} (frozen agents in {zoo_dir()}; "
        f"installed packages add theirs through the entry point group {ENTRY_POINT_GROUP!r})"
    )


def make(name: str, *, action: str | None = None, env=None, **interface):
    """Zoo agent `name` emitting `action` actions.

    interface: what the agent needs to know about the env (`EnvInterface` fields: dt,
    wheelbase, max_steering, max_steering_rate, observations, observation_space), or
    `env=` a marl_drive env to read them (and its action type) from; explicit settings win.
    """
    spec = info(name)
    if env is not None:
        env_action, iface = interface_of(env, **interface)
        action = env_action if action is None else action
    else:
        iface = make_interface(EnvInterface(), interface)
    if action is None:
        raise ValueError(f"zoo.make({name!r}): give action= (one of {list(spec.actions)}) or env=")
    if action not in ACTION_TYPES:
        raise ValueError(f"action={action!r} is not an action type; valid: {list(ACTION_TYPES)}")
    if action not in spec.actions:
        raise ValueError(f"zoo agent {spec.name!r} cannot emit {action!r} actions; it emits {list(spec.actions)}")
    needed = spec.observations[action]
    if iface.observations is not None:
        missing = [k for k in needed if k not in iface.observations]
        if missing:
            raise ValueError(
                f"zoo agent {spec.name!r} with {action!r} actions reads the observations "
                f"{list(needed)}; the env lacks {missing} (it has {list(iface.observations)}): "
                f"add them to observations="
            )
    agent = spec.factory(action=action, interface=iface)
    if not callable(getattr(agent, "act", None)):
        raise ValueError(
            f"zoo agent {spec.name!r}: its factory {_qualname(spec.factory)} returned {agent!r}, "
            "which has no act(obs) method"
        )
    # the registration is the truth about what the agent is; missing optional parts get defaults
    attributes: dict[str, object] = {
        "name": spec.name,
        "action": action,
        "actions": spec.actions,
        "observations": needed,
    }
    if getattr(agent, "sumo_driven", None) is None:
        attributes["sumo_driven"] = False
    if not callable(getattr(agent, "reset", None)):
        attributes["reset"] = lambda seed=None: None
    try:
        for attr, value in attributes.items():
            setattr(agent, attr, value)
    except AttributeError as exc:
        raise ValueError(
            f"zoo agent {spec.name!r}: cannot set {attr!r} on {agent!r} ({exc}); let the "
            "agent's attributes be set, or subclass marl_drive.zoo.ZooAgent"
        ) from exc
    return agent


_builtins_loaded = False


def _load_builtins() -> None:
    global _builtins_loaded
    if not _builtins_loaded:
        _builtins_loaded = True
        from . import builtin  # noqa: F401  (registers random-v0, keep_lane-v0, sumo-v0)

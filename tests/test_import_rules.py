"""The direction of imports (docs/architecture.md): the env core imports only itself, the
scenarios and the shared constants; neither the core nor EnvConfig imports the zoo (the env
factory hands the core its zoo agents); the zoo reads the env's vocabulary from
marl_drive.constants and never imports the env."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "marl_drive"
CORE = sorted((PACKAGE / "envs" / "core").glob("*.py"))
SETTINGS = [PACKAGE / "envs" / "config.py", PACKAGE / "envs" / "social.py"]
ZOO = sorted((PACKAGE / "zoo").glob("*.py"))


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _type_checking_only(node: ast.AST, parents: dict) -> bool:
    while node in parents:
        node = parents[node]
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            return True
    return False


def imports_of(path: Path) -> set[str]:
    """Every module `path` imports, at the top or inside functions (absolute names; names
    imported from a package count as its submodules too), apart from `if TYPE_CHECKING:`."""
    tree = ast.parse(path.read_text(), str(path))
    parents = {child: node for node in ast.walk(tree) for child in ast.iter_child_nodes(node)}
    package = module_name(path) if path.name == "__init__.py" else module_name(path).rpartition(".")[0]
    found = set()
    for node in ast.walk(tree):
        if _type_checking_only(node, parents):
            continue
        if isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([node.module] if node.module else []))
            found.add(base)
            found |= {f"{base}.{alias.name}" for alias in node.names}
    return {name for name in found if name == "marl_drive" or name.startswith("marl_drive.")}


def test_the_module_name_resolution_of_this_test():
    social = PACKAGE / "envs" / "core" / "social.py"
    assert module_name(social) == "marl_drive.envs.core.social"
    assert {"marl_drive.constants", "marl_drive.envs.core.bubbles", "marl_drive.scenarios.spec"} <= imports_of(social)


@pytest.mark.parametrize("path", CORE + SETTINGS, ids=lambda p: module_name(p))
def test_the_core_and_the_env_settings_never_import_the_zoo(path):
    zoo = sorted(m for m in imports_of(path) if m == "marl_drive.zoo" or m.startswith("marl_drive.zoo."))
    assert not zoo, f"{module_name(path)} imports {zoo}: hand the core objects from the env factory instead"
    assert "marl_drive" not in imports_of(path), f"{module_name(path)} imports the marl_drive package itself"


@pytest.mark.parametrize("path", CORE, ids=lambda p: module_name(p))
def test_the_core_imports_only_itself_the_scenarios_and_the_constants(path):
    allowed = ("marl_drive.envs.core", "marl_drive.scenarios", "marl_drive.constants")
    bad = sorted(m for m in imports_of(path) if not any(m == a or m.startswith(a + ".") for a in allowed))
    assert not bad, f"{module_name(path)} imports {bad}; the core imports only {list(allowed)}"


@pytest.mark.parametrize("path", ZOO, ids=lambda p: module_name(p))
def test_the_zoo_never_imports_the_env(path):
    bad = sorted(m for m in imports_of(path) if m == "marl_drive.envs" or m.startswith("marl_drive.envs."))
    assert not bad, f"{module_name(path)} imports {bad}; the zoo reads the env's names from marl_drive.constants"


def _run(code: str) -> str:
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=PACKAGE.parent, timeout=300)
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


def test_importing_and_using_the_zoo_loads_no_env_module():
    """With the marl_drive package's own __init__ (which imports the envs) left out, the zoo
    lists, describes and makes its built-in agents without loading any marl_drive.envs module."""
    loaded = _run(
        "import sys, types\n"
        f"package = types.ModuleType('marl_drive'); package.__path__ = [{str(PACKAGE)!r}]\n"
        "sys.modules['marl_drive'] = package\n"
        "from marl_drive import zoo\n"
        "assert 'keep_lane-v0' in zoo.names() and zoo.info('random-v0').actions\n"
        "for action in ('lane', 'continuous', 'actuator_dynamic'):\n"
        "    zoo.make('keep_lane-v0', action=action); zoo.make('random-v0', action=action)\n"
        "print(sorted(m for m in sys.modules if m.startswith('marl_drive.envs')))\n"
    )
    assert loaded == "[]"


def test_env_settings_with_social_agents_load_no_zoo_module():
    loaded = _run(
        "import sys\n"
        "from marl_drive.envs import EnvConfig\n"
        "import marl_drive.envs.core\n"
        "EnvConfig(bubbles=[{'zone': {'circle': [0, 0, 10]}, 'agent': 'keep_lane-v0'}],\n"
        "          social_agents=[{'agent': 'random-v0', 'count': 2}])\n"
        "print(sorted(m for m in sys.modules if m.startswith('marl_drive.zoo')))\n"
    )
    assert loaded == "[]"


def test_a_core_with_social_agents_needs_them_handed_in():
    """DrivingCore(built, config) works as before without social agents; with them it asks
    for make_core (which makes the zoo agents), before SUMO starts."""
    from marl_drive import scenarios
    from marl_drive.envs import EnvConfig
    from marl_drive.envs.core import DrivingCore

    core = DrivingCore(scenarios.build("loop", 1), EnvConfig(seed=0))
    try:
        assert core.social is None and core.reset().alive.all()
        assert core.step(np.zeros(1, np.int64)).active.all()
    finally:
        core.close()
    config = EnvConfig(social_agents=[{"agent": "keep_lane-v0"}])
    built = scenarios.build("loop", 1, n_social=1)
    with pytest.raises(
        ValueError,
        match=r"no zoo agents were handed to DrivingCore: build the core with "
        r"marl_drive\.envs\.make_core",
    ):
        DrivingCore(built, config)
    with pytest.raises(ValueError, match=r"no agent for the zoo name\(s\) \['keep_lane-v0'\].*make_core makes them"):
        DrivingCore(built, config, social_agents={"random-v0": object()})

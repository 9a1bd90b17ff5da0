"""marl_drive as a package: the presets ship inside it, a user's config folder adds presets
beside them, the version and the installation are recorded, and `python -m build` gives a
wheel holding the package and nothing else, with complete metadata. (.ci/run installs that
wheel into a fresh venv and trains, evaluates and runs a study cell from outside the clone.)"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tarfile
import zipfile
from email.parser import Parser
from pathlib import Path

import pytest

import marl_drive
from marl_drive.cli import main as cli_main
from marl_drive.train import ConfigError, compose
from marl_drive.train.config import CONFIG_DIR, CONFIG_DIR_ENV, user_config_dirs
from marl_drive.train.run import git_revision, installation

REPO = Path(__file__).resolve().parents[1]


def write(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


@pytest.fixture
def my_configs(tmp_path, monkeypatch):
    """A user's config folder with a scenario and an algorithm preset of its own."""
    monkeypatch.delenv(CONFIG_DIR_ENV, raising=False)
    folder = tmp_path / "my_configs"
    write(
        folder / "scenario" / "busy_merge.yaml",
        "defaults:\n  - scenario_schema\nname: merge\nparams: {flow_rate: 1200}\n",
    )
    write(folder / "algo" / "fast_ppo.yaml", "# PPO with a larger step\ndefaults:\n  - ppo_schema\nlr: 0.001\n")
    return folder


def test_built_in_presets_live_inside_the_package():
    assert Path(marl_drive.__file__).parent / "configs" == CONFIG_DIR
    assert (CONFIG_DIR / "train.yaml").is_file()
    assert not (REPO / "configs").exists(), "one copy of the presets: marl_drive/configs"
    assert {p.stem for p in (CONFIG_DIR / "algo").glob("*.yaml")} == {"dqn", "mappo", "ppo", "sac"}


def test_a_config_folder_adds_presets_beside_the_built_in_ones(my_configs, monkeypatch):
    with pytest.raises(ConfigError, match=r"unknown scenario config 'busy_merge'.*--config-dir"):
        compose(["scenario=busy_merge"])
    cfg = compose(["algo=fast_ppo", "scenario=busy_merge", "env.n_agents=2"], config_dirs=[my_configs])
    assert cfg.algo.name == "ppo" and cfg.algo.lr == 0.001 and cfg.algo.epochs == 4  # the schema's defaults
    assert cfg.scenario.name == "merge" and cfg.scenario.params.flow_rate == 1200
    assert compose(["scenario=roundabout"], config_dirs=[my_configs]).scenario.name == "roundabout"
    monkeypatch.setenv(CONFIG_DIR_ENV, str(my_configs))  # the same through the environment
    assert compose(["scenario=busy_merge"]).scenario.params.flow_rate == 1200
    # the user's presets are checked against the schemas like ours
    write(my_configs / "algo" / "typo.yaml", "defaults:\n  - ppo_schema\nlearning_rate: 0.1\n")
    with pytest.raises(ConfigError, match="learning_rate"):
        compose(["algo=typo"])


def test_bad_config_folders_are_errors_that_say_what_to_do(my_configs, tmp_path):
    with pytest.raises(ConfigError, match=r"'/nonexistent/presets' \(from config_dirs\) is not a folder"):
        user_config_dirs(["/nonexistent/presets"])
    write(tmp_path / "flat" / "busy.yaml", "name: merge\n")
    with pytest.raises(ConfigError, match=r"none of the group folders .*scenario/NAME.yaml"):
        user_config_dirs([tmp_path / "flat"])
    write(tmp_path / "primary" / "train.yaml", "seed: 3\n")
    with pytest.raises(ConfigError, match="cannot replace the primary config"):
        user_config_dirs([tmp_path / "primary"])
    write(my_configs / "scenario" / "merge.yaml", "defaults:\n  - scenario_schema\nname: loop\n")
    with pytest.raises(
        ConfigError,
        match=r"scenario/merge.yaml has the name of the preset .*configs/scenario/"
        r"merge.yaml \(scenario=merge\); rename yours",
    ):
        compose(["scenario=merge"], config_dirs=[my_configs])


def test_cli_config_dir_and_version(my_configs, monkeypatch, capsys):
    monkeypatch.setenv(CONFIG_DIR_ENV, "")  # restored after the test: --config-dir sets it for subprocesses
    assert cli_main(["train", "--config-dir", str(my_configs), "algo=fast_ppo", "scenario=busy_merge", "--help"]) == 0
    out = capsys.readouterr().out
    assert "busy_merge" in out and "fast_ppo" in out and "PPO with a larger step" in out
    assert "  algo.lr = 0.001" in out and "flow_rate=1200" not in out  # the preset's own settings
    assert os.environ[CONFIG_DIR_ENV] == str(my_configs.resolve())
    assert cli_main(["eval", f"--config-dir={my_configs.parent / 'not_there'}", "policy=random"]) == 2
    assert "is not a folder" in capsys.readouterr().err
    assert cli_main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"marl-drive {marl_drive.__version__}"


def test_provenance_names_the_installation_and_no_stray_git_revision(tmp_path):
    here = installation()
    assert here["version"] == marl_drive.__version__ and here["path"] == str(Path(marl_drive.__file__).parent)
    assert here["kind"] in ("editable", "source", "wheel")
    assert git_revision()["revision"]  # the tests run from a checkout
    # a copy of the package inside some other git work tree (a venv inside a project's repo):
    # that tree's revision is not marl_drive's
    site = tmp_path / "project" / "venv" / "site-packages"
    shutil.copytree(REPO / "marl_drive", site / "marl_drive", ignore=shutil.ignore_patterns("__pycache__"))
    subprocess.run(["git", "init", "-q", str(tmp_path / "project")], check=True)
    code = "import json; from marl_drive.train.run import git_revision as g; print(json.dumps(g()))"
    env = {**os.environ, "PYTHONPATH": str(site)}
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, cwd=tmp_path, capture_output=True, text=True, check=True
    ).stdout
    assert json.loads(out.strip().splitlines()[-1]) == {"revision": None, "dirty": None}


@pytest.fixture(scope="module")
def dists(tmp_path_factory):
    """The wheel and the sdist, built from this checkout as `python -m build` does (without
    a fresh build venv: the test venv has the build requirements)."""
    out = tmp_path_factory.mktemp("dist")
    src = tmp_path_factory.mktemp("src") / "marl_drive"  # a copy: the build writes egg-info into its tree
    tracked = subprocess.run(["git", "ls-files", "-z"], cwd=REPO, capture_output=True, check=True).stdout
    for name in filter(None, tracked.decode().split("\0")):
        if (REPO / name).is_file():
            (src / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(REPO / name, src / name)
    subprocess.run(
        [sys.executable, "-m", "build", "--no-isolation", "--outdir", str(out), str(src)],
        check=True,
        capture_output=True,
    )
    (wheel,) = out.glob("*.whl")
    (sdist,) = out.glob("*.tar.gz")
    return wheel, sdist, src


def test_the_wheel_holds_the_package_with_its_data_and_nothing_else(dists):
    wheel, _, src = dists
    names = zipfile.ZipFile(wheel).namelist()
    info = f"marl_drive-{marl_drive.__version__}.dist-info/"
    assert all(n.startswith(("marl_drive/", info)) for n in names), "only the package and its metadata"
    assert not [n for n in names if "__pycache__" in n or n.endswith(".pyc")]
    package = {str(p.relative_to(src)) for p in (src / "marl_drive").rglob("*") if p.is_file()}
    assert package - set(names) == set(), "every file of the package, presets included"
    assert {
        "marl_drive/configs/train.yaml",
        "marl_drive/configs/scenario/merge.yaml",
        info + "licenses/LICENSE",
        info + "entry_points.txt",
    } <= set(names)
    assert "marl-drive = marl_drive.cli:main" in zipfile.ZipFile(wheel).read(info + "entry_points.txt").decode()


def test_the_metadata_is_complete(dists):
    wheel, sdist, _ = dists
    meta = Parser().parsestr(
        zipfile.ZipFile(wheel).read(f"marl_drive-{marl_drive.__version__}.dist-info/METADATA").decode()
    )
    assert meta["Name"] == "marl_drive" and meta["Version"] == marl_drive.__version__
    assert meta["Summary"] and meta["Description-Content-Type"] == "text/markdown"
    assert meta.get_payload().startswith("# marl_drive")  # the README
    assert meta["License-Expression"] == "MIT" and meta["License-File"] == "LICENSE"
    assert meta["Requires-Python"] and len(meta.get_all("Classifier")) >= 5
    assert {"ray", "sb3", "rllib", "compare", "docs", "test"} <= set(meta.get_all("Provides-Extra"))
    urls = dict(u.split(", ", 1) for u in meta.get_all("Project-URL"))
    assert {"Homepage", "Documentation", "Repository", "Issues"} <= set(urls), urls
    assert all(u.startswith("https://") for u in urls.values())
    requires = meta.get_all("Requires-Dist")
    assert any(r.startswith("torch<2.14,>=2.13") for r in requires) and any('extra == "ray"' in r for r in requires)
    with tarfile.open(sdist) as archive:
        members = archive.getnames()
    top = f"marl_drive-{marl_drive.__version__}/"
    assert {top + "LICENSE", top + "README.md", top + "pyproject.toml", top + "marl_drive/configs/train.yaml"} <= set(
        members
    )
    assert not [m for m in members if m.startswith((top + "tests", top + "results", top + "runs"))]


def test_pyarrow_and_libsumo_in_one_process():
    """libsumo warns when pyarrow is another release than its own libarrow (ray[rllib] brings
    pyarrow 26, libsumo 1.28 links libarrow 23). tests/pyarrow_mix.py shows the mix is harmless:
    both libarrows load side by side, an episode is bit for bit the one without pyarrow, and
    SUMO's parquet output is read by pyarrow. The wheel smoke in .ci/run installs pyarrow 26 and
    runs it there; here it runs where pyarrow is installed."""
    pytest.importorskip("pyarrow")
    done = subprocess.run(
        [sys.executable, str(REPO / "tests" / "pyarrow_mix.py")], capture_output=True, text=True, timeout=600
    )
    assert done.returncode == 0, done.stdout + done.stderr
    report = json.loads(done.stdout.strip().splitlines()[-1])
    assert report["episode_with_pyarrow"] == report["episode_without_pyarrow"]

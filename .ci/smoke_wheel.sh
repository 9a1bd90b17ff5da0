#!/usr/bin/env bash
# marl_drive as a user gets it: `python -m build` makes the wheel and the sdist, the wheel goes
# into a fresh venv outside the clone, and every command runs once, on tiny budgets, from a
# folder that is not the clone (so nothing can be found next to the package by accident).
#   bash .ci/smoke_wheel.sh   (after `make setup`; PYTHON: the interpreter of the fresh venv,
#                              BUILD_PYTHON: one with `build` installed, default .venv's)
set -euo pipefail
repo="$(cd "$(dirname "$0")/.." && pwd)"
PYTHON="${PYTHON:-python3}"
BUILD_PYTHON="${BUILD_PYTHON:-$repo/.venv/bin/python}"
work="$(mktemp -d /tmp/marl_drive_wheel.XXXXXX)"
trap 'rm -rf "$work"' EXIT
unset PYTHONPATH
start=$SECONDS
step() { echo "--- wheel smoke [$((SECONDS - start)) s]: $*"; }
quiet_pip() {  # pip, without the notes about this machine's local index folders
    "$bin/python" -m pip "$@" 2>&1 | { grep -v "is ignored: it is neither a file nor a directory" || true; }
    return "${PIPESTATUS[0]}"
}

step "python -m build (wheel and sdist, in an isolated build env)"
"$BUILD_PYTHON" -m build --outdir "$work/dist" "$repo" > "$work/build.log" 2>&1 \
    || { cat "$work/build.log"; exit 1; }
rm -rf "$repo/build" "$repo/marl_drive.egg-info"
wheel="$(ls "$work"/dist/marl_drive-*.whl)"
ls "$work"/dist

step "fresh venv, torch 2.13.0 (CPU) first, then the wheel"
"$PYTHON" -m venv "$work/venv"
bin="$work/venv/bin"
# --no-compile: byte-compile only what is imported, not all of torch's files
quiet_pip install --quiet --no-compile "torch==2.13.0"
quiet_pip install --quiet --no-compile "$wheel"
quiet_pip install --quiet --dry-run "$wheel[ray,compare]"  # the extras resolve

mkdir "$work/home" && cd "$work/home"
export MARL_DRIVE_CACHE="$work/cache" MARL_DRIVE_ZOO="$work/zoo"
"$bin/python" - "$work/venv" <<'EOF'
import sys
import marl_drive
assert marl_drive.__file__.startswith(sys.argv[1]), f"marl_drive imported from {marl_drive.__file__}"
print("marl_drive from", marl_drive.__file__)
EOF
md="$bin/marl-drive"
"$md" --version
"$md" scenarios
"$md" run merge --agents 2 --episodes 1 --policy keep_lane
"$md" demo roundabout --agents 1 --frame-every 20 --out demo.gif

TRAIN=(scenario=merge env.n_agents=2 scenario.params.episode_steps=40 model=small logger=csv logger.progress_bar=false
       collector.frames_per_batch=32 collector.total_frames=64)
step "train each algorithm"
"$md" train algo=ppo "${TRAIN[@]}" algo.minibatch_size=16 algo.epochs=1 run_dir=runs/ppo
"$md" train algo=dqn "${TRAIN[@]}" collector.isolate=false algo.warmup_frames=0 algo.batch_size=8 algo.updates_per_batch=1 \
    run_dir=runs/dqn
"$bin/python" -m marl_drive.train.sac "${TRAIN[@]}" collector.isolate=false env.action=continuous algo.warmup_frames=0 \
    algo.batch_size=8 algo.updates_per_batch=1 run_dir=runs/sac
# provenance: the wheel's version and installation, no git revision (no checkout here)
"$bin/python" - "$work/venv" "$("$md" --version)" <<'EOF'
import json, sys
p = json.load(open("runs/ppo/provenance.json"))
assert p["marl_drive"]["kind"] == "wheel" and sys.argv[2] == f"marl-drive {p['marl_drive']['version']}", p
assert p["marl_drive"]["path"].startswith(sys.argv[1]) and p["git"]["revision"] is None, p
print("provenance:", p["marl_drive"], p["git"])
EOF

step "eval a checkpoint and a baseline"
"$md" eval checkpoint=runs/dqn episodes=1 video=false
"$md" eval policy=sumo scenario=merge env.n_agents=2 scenario.params.episode_steps=40 episodes=1 out=sumo.json

step "zoo add / list"
"$md" zoo add runs/ppo smoke_ppo-v0
"$md" zoo list > zoo.txt  # a file: grep -q on a pipe could cut it
grep -q smoke_ppo-v0 zoo.txt

step "a config folder of one's own, and a study cell that uses it (in its subprocess)"
mkdir -p my_configs/scenario
printf 'defaults:\n  - scenario_schema\nname: merge\nparams: {episode_steps: 40, flow_rate: 900}\n' \
    > my_configs/scenario/short_merge.yaml
"$md" study scaling --config-dir my_configs name=smoke scenario=short_merge n_agents=[2] share_params=[true] \
    seeds=[0] frames=64 env_steps=20 eval_episodes=1 eval_points=1 \
    'train_args=[model=small,collector.frames_per_batch=32,algo.minibatch_size=16,algo.epochs=1]'
test -f study/smoke/report.md

step "the Python API, and the frozen zoo agent drives"
"$bin/python" - <<'EOF'
import marl_drive
from marl_drive.policies import make_policy
from marl_drive.train import compose

env = marl_drive.make_env("merge", n_agents=2, seed=0, episode_steps=40)
policy = make_policy("smoke_ppo-v0", env, seed=0)
obs, infos = env.reset(seed=0)
steps = 0
while env.agents:
    obs, rewards, terms, truncs, infos = env.step(policy(obs))
    steps += 1
env.close()
cfg = compose(["algo=sac", "scenario=roundabout"])
assert steps > 0 and cfg.algo.name == "sac" and cfg.scenario.name == "roundabout"
print(f"make_env, the zoo agent smoke_ppo-v0 ({steps} steps) and compose work")
EOF
step "pyarrow 26 (what ray[rllib] brings) beside libsumo's own libarrow 23: tests/pyarrow_mix.py"
quiet_pip install --quiet "pyarrow==26.0.1"
"$bin/python" "$repo/tests/pyarrow_mix.py" | tail -1
step "ok: every command ran from the installed wheel"

"""pyarrow and libsumo in one process: does the mix break?

libsumo's wheel carries its own libarrow (libsumo.libs/libarrow-<hash>.so.2300, for SUMO's
parquet outputs) and warns at import when the installed pyarrow is another release (ray[rllib]
brings pyarrow 26). This script loads pyarrow first, as an RLlib process does, then marl_drive,
and checks that (1) both libarrows are mapped side by side, (2) an episode gives exactly the
observations and rewards of the same episode in a process without pyarrow (a child process
started by this script), (3) SUMO's own parquet writer works and pyarrow reads its file.
Run: python tests/pyarrow_mix.py (needs pyarrow installed); tests/test_packaging.py and the
wheel smoke of .ci/run both run it. Prints one JSON line; exit 1 when a check fails.
"""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
import tempfile
from pathlib import Path

WITHOUT = "--without-pyarrow"


def episode_digest() -> dict:
    """One merge episode, fixed actions: a digest of every observation and reward."""
    import numpy as np

    import marl_drive

    env = marl_drive.make_env("merge", n_agents=2, seed=0, episode_steps=120)
    digest, steps, total = hashlib.sha256(), 0, 0.0
    try:
        obs, _ = env.reset(seed=0)
        while env.agents:
            actions = {a: (steps // 10 + i) % 4 for i, a in enumerate(env.agents)}
            obs, rewards, _, _, _ = env.step(actions)
            for agent in sorted(obs):
                for kind in sorted(obs[agent]):
                    value = obs[agent][kind]
                    leaves = value.values() if isinstance(value, dict) else [value]
                    for leaf in leaves:
                        digest.update(np.ascontiguousarray(leaf).tobytes())
            digest.update(np.array([rewards[a] for a in sorted(rewards)], dtype=np.float64).tobytes())
            total += sum(rewards.values())
            steps += 1
    finally:
        env.close()
    return {"steps": steps, "return": round(total, 6), "digest": digest.hexdigest()}


def mapped_libarrows() -> list[str]:
    maps = Path("/proc/self/maps").read_text().splitlines()
    return sorted({line.split()[-1] for line in maps if "libarrow" in line.split()[-1] and ".so" in line})


def sumo_parquet_rows() -> int:
    """SUMO writes an FCD output as parquet through its own libarrow; pyarrow reads it back."""
    import libsumo
    import pyarrow.parquet as pq

    from marl_drive.scenarios import build
    from marl_drive.scenarios.cache import sumo_binary

    built = build("merge", 2)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "fcd.parquet"
        libsumo.start(
            [
                sumo_binary("sumo"),
                "-n",
                str(built.net_file),
                "-r",
                ",".join(map(str, built.route_files)),
                "--fcd-output",
                str(out),
                "--end",
                "30",
                "--no-step-log",
                "--no-warnings",
            ]
        )
        try:
            for _ in range(300):
                libsumo.simulationStep()
        finally:
            libsumo.close()
        table = pq.read_table(out)
        assert {"vehicle_id", "vehicle_x", "vehicle_y"} <= set(table.column_names), table.column_names
        return table.num_rows


def main() -> int:
    if WITHOUT in sys.argv:
        result = episode_digest()
        result["pyarrow_loaded"] = "pyarrow" in sys.modules
        print(json.dumps(result))
        return 0
    import libsumo
    import pyarrow

    mix = episode_digest()
    libarrows = mapped_libarrows()
    rows = sumo_parquet_rows()
    child = subprocess.run([sys.executable, __file__, WITHOUT], capture_output=True, text=True, timeout=600)
    if child.returncode != 0:
        print(child.stderr, file=sys.stderr)
        return 1
    alone = json.loads(child.stdout.strip().splitlines()[-1])  # libsumo's own warning lines come first
    child_loaded_pyarrow = alone.pop("pyarrow_loaded")
    report = {
        "pyarrow": pyarrow.__version__,
        "libsumo": libsumo.__version__,
        "libsumo_arrow_so": libsumo.simulation.getParameter("", "buildConfig.ARROW_SO_VERSION"),
        "libarrows_mapped": libarrows,
        "episode_with_pyarrow": mix,
        "episode_without_pyarrow": alone,
        "sumo_parquet_rows": rows,
    }
    print(json.dumps(report))
    checks = {
        "both libarrows mapped": any("libsumo.libs" in p or "eclipse_sumo.libs" in p for p in libarrows)
        and any("pyarrow" in p for p in libarrows),
        "the child ran without pyarrow": not child_loaded_pyarrow,
        "the same episode with and without pyarrow": mix == alone and mix["steps"] > 0,
        "SUMO's parquet output read by pyarrow": rows > 0,
    }
    failed = [name for name, ok in checks.items() if not ok]
    if failed:
        print(f"pyarrow_mix: failed: {failed}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())

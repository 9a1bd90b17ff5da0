"""Training that survives faults: a run killed with SIGKILL between or during checkpoint
writes resumes from its last complete checkpoint, reaches its budget, and leaves a clean
run folder (no half-written checkpoint, `latest` loadable, CSV logs without duplicates)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from tensordict.nn import TensorDictModule

from marl_drive.collectors import make_collector
from marl_drive.train import compose
from marl_drive.train.common import Counters, batches, find_checkpoint, load_checkpoint, start_run, worker_envs
from procs import processes

FPB, BUDGET = 16, 16 * 12
ARGS = [
    "scenario=loop",
    "env.n_agents=2",
    "model=small",
    "logger=csv",
    "algo.minibatch_size=8",
    "algo.epochs=1",
    f"collector.frames_per_batch={FPB}",
    f"collector.total_frames={BUDGET}",
    "checkpoint_every=1",
    "keep_checkpoints=100",
]


STARTED: list[subprocess.Popen] = []


@pytest.fixture(autouse=True)
def _kill_leftovers():
    yield
    while STARTED:  # a failed test must not leave a training run behind
        proc = STARTED.pop()
        if proc.poll() is None:
            proc.kill()
            proc.communicate()


def ppo(run: Path, *extra: str) -> subprocess.Popen:
    proc = subprocess.Popen(
        [sys.executable, "-m", "marl_drive.train.ppo", *ARGS, f"run_dir={run}", *extra],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        # Ctrl-C must reach the run even when this suite was started in the background, where
        # the shell ignores SIGINT for it and a child would inherit that (no KeyboardInterrupt)
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    STARTED.append(proc)
    return proc


def csv_steps(run: Path, name: str = "loss_objective") -> list[int]:
    lines = (run / "csv" / "scalars" / f"{name}.csv").read_text().splitlines()
    return [int(line.split(",")[0]) for line in lines]


def test_sigkilled_run_resumes_from_its_last_checkpoint(tmp_path):
    run = tmp_path / "run"
    proc = ppo(run)
    folder = run / "checkpoints"
    deadline = time.monotonic() + 60
    while len(list(folder.glob("iter_*.pt"))) < 2:
        assert proc.poll() is None, proc.communicate()[1][-2000:]
        assert time.monotonic() < deadline, "no two checkpoints within 60 s"
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    # a kill mid-write leaves at most a *.tmp, never a truncated iter_*.pt; plant one to be sure
    (folder / "iter_999999.pt.tmp").write_bytes(b"half a checkpoint")
    last = load_checkpoint(run)  # `latest` names a complete, loadable file
    k = last["counters"]["iterations"]
    assert k >= 2 and last["counters"]["frames"] == k * FPB
    assert k < BUDGET // FPB, "the run finished before it was killed: make iterations slower"
    # a kill between logging and checkpointing leaves rows of iterations past the checkpoint,
    # a kill mid-write a cut line: plant both to be sure
    for name in ("loss_objective", "frames"):
        with open(run / "csv" / "scalars" / f"{name}.csv", "a") as f:
            f.write(f"{(k + 1) * FPB},0.5\n{(k + 2) * FPB}")

    resumed = ppo(run, f"resume={run}")
    out, err = resumed.communicate(timeout=120)
    assert resumed.returncode == 0, err[-3000:]
    assert f"iteration {k}, {k * FPB} frames" in err
    final = load_checkpoint(run)
    assert final["counters"]["frames"] == BUDGET and final["counters"]["iterations"] == BUDGET // FPB
    # the first iteration after resume is the checkpoint's + 1, and continues its frames
    after = torch.load(folder / f"iter_{k + 1:06d}.pt", weights_only=False)["counters"]
    assert after["iterations"] == k + 1 and after["frames"] == (k + 1) * FPB
    assert not list(folder.glob("*.tmp"))
    assert find_checkpoint(run).name == f"iter_{BUDGET // FPB:06d}.pt"
    # CSV: one row per iteration, rows before the checkpoint kept, rows after it (logged by the
    # killed run, redone by the resumed one) replaced, no duplicates or cut lines
    for name in ("loss_objective", "frames"):
        assert csv_steps(run, name) == [FPB * i for i in range(1, BUDGET // FPB + 1)], name


def worker_pids(parent: int) -> list[int]:
    """Collection worker processes of `parent` (multiprocessing spawn children; not its
    resource tracker)."""
    return sorted(pid for pid, ppid, argv in processes() if ppid == parent and "spawn_main" in " ".join(argv))


@pytest.mark.parametrize(
    "workers, prefetch",
    [(1, False), (2, False), (1, True), (2, True)],  # 1: the default, a single worker; prefetch: killed while
    ids=["1-worker", "2-workers", "1-worker-prefetch", "2-workers-prefetch"],  # the learner may wait on a batch
)
def test_a_sigkilled_worker_is_replaced_and_the_run_reaches_its_budget(tmp_path, workers, prefetch):
    run, budget = tmp_path / "run", FPB * 24
    proc = ppo(
        run, f"collector.workers={workers}", f"collector.total_frames={budget}", f"collector.prefetch={prefetch}"
    )
    folder = run / "checkpoints"
    deadline = time.monotonic() + 120
    while not (folder / "iter_000002.pt").exists() or len(worker_pids(proc.pid)) < workers:
        assert proc.poll() is None, proc.communicate()[1][-2000:]
        assert time.monotonic() < deadline, "no two iterations within 120 s"
        time.sleep(0.02)
    victim = worker_pids(proc.pid)[0]
    os.kill(victim, signal.SIGKILL)  # a SUMO crash takes its worker process down the same way
    killed_at = len(list(folder.glob("iter_*.pt")))
    out, err = proc.communicate(timeout=180)
    assert proc.returncode == 0, err[-3000:]
    assert killed_at < budget // FPB, "the run finished before the kill: make it longer"
    assert f"dead worker 0 (pid {victim}, exit code -9)" in err
    final = load_checkpoint(run)
    assert final["counters"]["frames"] == budget and final["counters"]["worker_restarts"] == 1
    restarts = (run / "csv" / "scalars" / "worker_restarts.csv").read_text().splitlines()
    assert restarts[0].endswith(",0.0") and restarts[-1].endswith(",1.0")
    assert victim not in worker_pids(proc.pid)


def test_ctrl_c_while_collecting_saves_the_iterations_done(tmp_path):
    """No periodic checkpoint is due (checkpoint_every=1000); Ctrl-C (SIGINT) during the
    second batch's collection saves iteration 1 before the run stops, and resume goes on."""
    run, fpb = tmp_path / "run", 2000  # a batch collects for seconds, its update takes ~0.1 s
    args = [
        "checkpoint_every=1000",
        f"collector.frames_per_batch={fpb}",
        f"collector.total_frames={fpb * 2}",
        "algo.minibatch_size=500",
    ]
    proc = ppo(run, *args)
    frames_log = run / "csv" / "scalars" / "frames.csv"
    deadline = time.monotonic() + 120
    while not (frames_log.is_file() and frames_log.read_text().strip()):  # iteration 1 is logged
        assert proc.poll() is None, proc.communicate()[1][-2000:]
        assert time.monotonic() < deadline, "no iteration within 120 s"
        time.sleep(0.01)
    time.sleep(0.5)  # into the second batch's collection
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode != 0 and "KeyboardInterrupt" in err, err[-2000:]
    assert "iterations up to 1 are saved" in err, err[-2000:]
    saved = load_checkpoint(run)
    assert saved["counters"]["iterations"] == 1 and saved["counters"]["frames"] == fpb

    resumed = ppo(run, *args, f"resume={run}")
    out, err = resumed.communicate(timeout=180)
    assert resumed.returncode == 0, err[-3000:]
    assert load_checkpoint(run)["counters"]["frames"] == fpb * 2


class NoisyKeepLane(torch.nn.Module):
    """keep_lane for every ego, and a draw from the process' torch RNG recorded each step:
    the noise a stochastic policy's sampling would use."""

    def forward(self, mask):
        return torch.zeros(mask.shape, dtype=torch.int64), torch.rand(())


def test_workers_draw_their_exploration_noise_from_seeded_generators():
    def noise(*extra):
        cfg = compose(
            ["scenario=loop", "env.n_agents=2", "collector.frames_per_batch=16", "collector.total_frames=16", *extra]
        )
        policy = TensorDictModule(
            NoisyKeepLane(), in_keys=[("agents", "mask")], out_keys=[("agents", "action"), "noise"]
        )
        collector = make_collector(cfg, worker_envs(cfg), policy, Counters())
        try:
            return next(iter(collector)).get("noise").reshape(cfg.collector.workers, -1)  # (worker, step)
        finally:
            collector.shutdown()

    two = noise("collector.workers=2")
    assert not torch.equal(two[0], two[1]), "each worker has a seed of its own"
    assert torch.equal(noise("collector.workers=2"), two), "the same config draws the same noise"
    assert torch.equal(noise(), noise()), "a single worker process too"


def test_only_failures_from_outside_the_learner_save_and_never_over_the_resumed_checkpoint(tmp_path):
    """`common.batches` over plain iterables that fail after some batches: a learner-side
    error (a ValueError, e.g. NaN logits) saves nothing; Ctrl-C before the first batch of a
    resumed run leaves its checkpoint alone; Ctrl-C after a new iteration saves that one."""
    cfg = compose(["scenario=loop", "logger=csv", f"run_dir={tmp_path / 'run'}"])
    folder = tmp_path / "run" / "checkpoints"

    def failing(n_batches: int, error: BaseException):
        yield from range(n_batches)
        raise error

    def consume(counters, n_batches, error):
        run = start_run(cfg)
        try:
            for _ in batches(failing(n_batches, error), run, counters, lambda: {"networks": {}}):
                counters.iterations += 1
        finally:
            run.close()

    with pytest.raises(ValueError):
        consume(Counters(), 1, ValueError("logits are NaN"))
    assert not folder.exists() or not list(folder.glob("iter_*.pt"))
    with pytest.raises(KeyboardInterrupt):
        consume(Counters(iterations=2, frames=32), 0, KeyboardInterrupt())  # as if resumed at iteration 2
    assert not folder.exists() or not list(folder.glob("iter_*.pt"))
    with pytest.raises(KeyboardInterrupt):
        consume(Counters(iterations=2, frames=32), 1, KeyboardInterrupt())
    assert [p.name for p in folder.glob("iter_*.pt")] == ["iter_000003.pt"]

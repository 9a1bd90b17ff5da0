"""Collection workers that may die. libsumo runs inside the worker's Python process, so a
SUMO crash (segfault, abort) takes the process with it. `SupervisedCollector` wraps a TorchRL
collector (worker processes, or Ray actors): when a worker is found dead it drops the batch
being collected, shuts the collector down hard, builds a new one (fresh SUMO processes, the
learner's current weights) and goes on; the learner process never waits on a dead worker.

Why a plain MultiSyncCollector is not enough: its batch loop polls the output queue with a
timeout and notices a dead worker within about a second, but `update_policy_weights_`
(default shared-memory scheme) then blocks on a queue read for that worker's
acknowledgement with no timeout. Here weights are shared without acknowledgements and worker
liveness is checked before every call that talks to the workers.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable

from ..errors import ConfigError
from .internals import dead_worker_processes, kill_worker_processes, shutdown_now

MAX_FAILURES_IN_A_ROW = 3  # rebuilt collectors that die before delivering a batch, before the run gives up


class WorkerFault(RuntimeError):
    """Collection workers kept dying: more restarts than `collector.max_worker_restarts`."""


class SupervisedCollector:
    """Iterates batches like a TorchRL collector and replaces dead workers.

    `build(frames, random_frames, generation)` makes the underlying collector for the frames
    still to collect (`generation` counts rebuilds, for fresh env seeds). `on_restart(reason)`
    is called once per rebuild, after the lost batch has been dropped."""

    def __init__(
        self,
        build: Callable,
        *,
        total_frames: int,
        random_frames: int,
        max_restarts: int,
        on_restart: Callable[[str], None],
        backend: str,
    ):
        self._build, self._on_restart = build, on_restart
        self.total_frames, self.random_frames, self.max_restarts = total_frames, random_frames, max_restarts
        self.backend = backend
        self.restarts = 0
        self.delivered = 0  # frames handed to the learner
        self._ray_errors = self._worker_errors()
        self._pending_fault: str | None = None
        self.collector = self._new_collector()
        self._iterator = None

    # -- the collector protocol used by the training scripts --------------------------------
    def __iter__(self):
        failures_in_a_row = 0
        while self.delivered < self.total_frames:
            if self._pending_fault is None:
                self._pending_fault = self._fault()
            if self._pending_fault is not None:
                failures_in_a_row += 1
                self._restart(self._pending_fault, failures_in_a_row)
                continue
            try:
                if self._iterator is None:
                    self._iterator = iter(self.collector)
                batch = next(self._iterator)
            except StopIteration:
                return
            except Exception as exc:  # a worker's death surfaces as RuntimeError, ValueError, OSError ...
                self._raise_if_misconfigured(exc)
                self._pending_fault = self._fault() or (
                    f"{type(exc).__name__}: {(str(exc).splitlines() or [''])[0]}"
                    if self._is_worker_death(exc)
                    else None
                )
                if self._pending_fault is None:
                    raise
                continue
            failures_in_a_row = 0
            self.delivered += batch.numel()
            yield batch

    def update_policy_weights_(self) -> None:
        """Send the learner's weights to live workers; a dead one is replaced at the next batch
        instead (the new collector starts from the learner's current weights anyway)."""
        if self._pending_fault is None:
            self._pending_fault = self._fault()
        if self._pending_fault is not None:
            return
        try:
            self.collector.update_policy_weights_()
        except Exception as exc:
            self._raise_if_misconfigured(exc)
            self._pending_fault = self._fault() or (
                f"{type(exc).__name__} while sending weights" if self._is_worker_death(exc) else None
            )
            if self._pending_fault is None:
                raise

    def shutdown(self) -> None:
        if self.collector is not None:
            self._shutdown_collector(hard=False)

    # -- internals -----------------------------------------------------------------------------
    def _new_collector(self):
        remaining = self.total_frames - self.delivered
        random_frames = max(0, self.random_frames - self.delivered) or None
        return self._build(remaining, random_frames, self.restarts)

    def _fault(self) -> str | None:
        dead = dead_worker_processes(self.collector) if self.backend == "local" else []
        return "dead " + ", ".join(dead) if dead else None

    def _is_worker_death(self, exc: BaseException) -> bool:
        """Whether `exc` (raised by the collector) says a worker is gone; anything else, an
        error in the env or the policy for instance, is the learner's to see."""
        if self.backend == "ray":
            return isinstance(exc, self._ray_errors)
        return False  # local: dead worker processes are found by asking them (`_fault`)

    def _raise_if_misconfigured(self, exc: BaseException) -> None:
        """A worker that raised while it was being built (its env, its policy) is not a worker
        death: a new one would fail the same way. Its error is the run's, at once."""
        if self.backend == "ray":
            from .ray import start_error

            problem = start_error(exc)
            if problem is not None:
                self._shutdown_collector(hard=True)
                raise ConfigError(problem) from None

    def _worker_errors(self) -> tuple[type[BaseException], ...]:
        if self.backend == "ray":
            from .ray import worker_errors

            return worker_errors()
        return ()

    def _shutdown_collector(self, hard: bool) -> None:
        collector, self.collector, self._iterator = self.collector, None, None
        if hard:
            kill_worker_processes(collector)
        try:
            shutdown_now(collector, raise_on_error=not hard)
        except Exception:
            if not hard:
                raise

    def _restart(self, reason: str, failures_in_a_row: int) -> None:
        self._shutdown_collector(hard=True)
        self.restarts += 1
        if self.restarts > self.max_restarts:
            raise WorkerFault(
                f"collection workers died {self.restarts} times (last: {reason}), more than "
                f"collector.max_worker_restarts={self.max_restarts}. See the workers' errors above"
            )
        if failures_in_a_row > MAX_FAILURES_IN_A_ROW:
            raise WorkerFault(
                f"collection workers died {failures_in_a_row} times in a row without delivering a "
                f"batch (last: {reason}); a run gives up after {MAX_FAILURES_IN_A_ROW} replacements "
                f"that die before their first batch, whatever collector.max_worker_restarts="
                f"{self.max_restarts}. See the workers' errors above"
            )
        t0 = time.perf_counter()
        self._pending_fault = None
        self.collector = self._new_collector()
        print(
            f"worker restart {self.restarts}: {reason}; dropped the batch being collected, replacement "
            f"collector built in {time.perf_counter() - t0:.1f} s",
            file=sys.stderr,
            flush=True,
        )
        self._on_restart(reason)

"""Collection workers that may die. libsumo runs inside the worker's Python process, so a
SUMO crash (segfault, abort) takes the process with it. `SupervisedCollector` wraps a TorchRL
collector (worker processes, or Ray actors): when a worker is found dead it drops the batch
being collected, shuts the collector down hard, builds a new one (fresh SUMO processes, the
learner's current weights) and goes on; the learner process never waits on a dead worker.

Why a plain MultiSyncCollector is not enough: its batch loop polls the output queue with a
timeout and notices a dead worker within about a second, but `update_policy_weights_`
(default shared-memory scheme) then blocks on a queue read for that worker's
acknowledgement with no timeout. Here weights are shared without acknowledgements (or, when
prefetching, with TorchRL's acknowledgements, whose waits time out) and worker liveness is
checked before every call that talks to the workers.

Prefetching (`prefetch=True`, `collector.prefetch`): while the learner updates on batch k,
the workers already collect batch k+1, so the two overlap on separate cores. The weights
the learner sends after its update reach the workers only once batch k+1 is in, between two
batches, while the workers wait: every batch comes whole from one set of weights, those of
the iteration before, and a run stays repeatable for a seed (TorchRL's asynchronous
collector, `collector.sync=false`, lets weights change in the middle of a batch instead).
The batch being collected is requested from a helper thread, which spends its time waiting
on the workers' queue; the learner's thread keeps the CPU. While the helper is in the
collector, the learner's thread leaves the collector and its processes alone: a dead worker
is reported by the helper's request, and a shutdown waits for it (after killing the
workers, when it must not wait for a batch).
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from concurrent.futures import TimeoutError as FutureTimeout

import torch

from ..errors import ConfigError
from .internals import dead_worker_processes, kill_worker_processes, shutdown_now

MAX_FAILURES_IN_A_ROW = 3  # rebuilt collectors that die before delivering a batch, before the run gives up
_END = object()  # what a prefetch returns when the collector has no batch left
PREFETCH_WAIT_S = 60.0  # a shutdown waits this long for the batch being prefetched, then kills the workers


class WorkerFault(RuntimeError):
    """Collection workers kept dying: more restarts than `collector.max_worker_restarts`."""


class SupervisedCollector:
    """Iterates batches like a TorchRL collector and replaces dead workers.

    `build(frames, random_frames, generation)` makes the underlying collector for the frames
    still to collect (`generation` counts rebuilds, for fresh env seeds). `on_restart(reason)`
    is called once per rebuild, after the lost batch has been dropped. `prefetch`: collect
    the next batch while the learner works on this one (see the module's docstring)."""

    def __init__(
        self,
        build: Callable,
        *,
        total_frames: int,
        random_frames: int,
        max_restarts: int,
        on_restart: Callable[[str], None],
        backend: str,
        prefetch: bool = False,
    ):
        self._build, self._on_restart = build, on_restart
        self.prefetch = prefetch
        self._fetcher: ThreadPoolExecutor | None = None
        self._next: Future | None = None  # the batch being prefetched
        self._weights_due = False  # the learner sent weights while a batch was being prefetched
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
            if self._pending_fault is None and self._next is None:  # in flight: the prefetch reports deaths
                self._pending_fault = self._fault()
            if self._pending_fault is not None:
                failures_in_a_row += 1
                self._restart(self._pending_fault, failures_in_a_row)
                continue
            try:
                batch = self._next_batch()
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
            if batch is _END:
                return
            failures_in_a_row = 0
            self.delivered += batch.numel()
            if self.prefetch and self.delivered < self.total_frames and self._pending_fault is None:
                self._start_prefetch()
            yield batch

    def update_policy_weights_(self) -> None:
        """Send the learner's weights to live workers; a dead one is replaced at the next batch
        instead (the new collector starts from the learner's current weights anyway). While a
        batch is being prefetched the weights wait for it to come in (see `_next_batch`)."""
        if self._next is not None:
            self._weights_due = True
            return
        self._send_weights()

    def _send_weights(self) -> None:
        self._weights_due = False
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
        if self._fetcher is not None:
            self._fetcher.shutdown(wait=False)
            self._fetcher = None

    # -- internals -----------------------------------------------------------------------------
    def _fetch(self):
        """The collector's next batch, or `_END`."""
        if self._iterator is None:
            self._iterator = iter(self.collector)
        return next(self._iterator, _END)

    def _start_prefetch(self) -> None:
        if self._fetcher is None:
            threads = torch.get_num_threads()  # the learner's, not OpenMP's default for a new thread
            self._fetcher = ThreadPoolExecutor(
                max_workers=1,
                thread_name_prefix="marl_drive-prefetch",
                initializer=torch.set_num_threads,
                initargs=(threads,),
            )
        self._next = self._fetcher.submit(self._fetch)

    def _next_batch(self):
        """The prefetched batch (waited for), else one fetched now. Weights the learner sent
        meanwhile go to the workers once it is in, before the next batch is asked for."""
        future = self._next
        if future is None:
            return self._fetch()
        try:
            batch = future.result()  # re-raises what collecting raised
        finally:  # interrupted (Ctrl-C) while the helper still collects: `_drop_prefetch` waits for it
            if future.done():
                self._next = None
        if self._weights_due:
            self._send_weights()
        return batch

    def _drop_prefetch(self, collector) -> None:
        """Wait for the batch being prefetched and drop it (the collector is about to go). A
        prefetch still running after a minute is stopped by killing the workers, so that the
        shutdown never runs beside it."""
        future, self._weights_due = self._next, False
        if future is None:
            return
        for attempt in range(3):
            try:
                future.result(timeout=PREFETCH_WAIT_S)
            except FutureTimeout:
                if attempt == 0:
                    print(
                        f"the batch being prefetched did not come in {PREFETCH_WAIT_S:.0f} s; stopping the workers",
                        file=sys.stderr,
                        flush=True,
                    )
                    kill_worker_processes(collector, join=False)
                continue
            except BaseException:  # noqa: S110 - a batch being dropped: its error is not the run's
                pass
            break
        self._next = None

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
        collector = self.collector
        if hard:  # signalled only: a prefetch waiting on them then fails at once, and it owns the processes
            kill_worker_processes(collector, join=False)
        self._drop_prefetch(collector)
        self.collector, self._iterator = None, None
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

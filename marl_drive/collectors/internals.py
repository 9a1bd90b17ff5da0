"""Every use of TorchRL collector internals, in one place: TorchRL has no public API to ask a
multi-process collector whether its worker processes are alive, or to kill them. (A worker's
death is told from other errors by asking the processes, not by the error's text.)
`tests/test_collectors.py` checks each assumption made here against the installed TorchRL,
so an upgrade that changes them fails loudly there.

- `collector.procs`: the worker processes (multiprocessing.Process) of a MultiSyncCollector;
  a single-process Collector has none.
- `proc._closed`: TorchRL closes every worker process once one died.
- `collector.shutdown(timeout=..., raise_on_error=...)`: the multi-process collector's
  shutdown takes both; the others take neither.
"""

from __future__ import annotations


def worker_processes(collector) -> list:
    """The worker processes of a multi-process TorchRL collector (empty for the others)."""
    return list(getattr(collector, "procs", ()))


def dead_worker_processes(collector) -> list[str]:
    """Worker processes of a multi-process TorchRL collector that have exited."""
    dead = []
    for i, proc in enumerate(worker_processes(collector)):
        try:
            if getattr(proc, "_closed", False):  # TorchRL closes every process once one died
                dead.append(f"worker {i} (closed)")
            elif not proc.is_alive():
                dead.append(f"worker {i} (pid {proc.pid}, exit code {proc.exitcode})")
        except ValueError:  # closed by TorchRL in the meantime
            dead.append(f"worker {i} (closed)")
    return dead


def kill_worker_processes(collector, join: bool = True) -> None:
    """SIGKILL the live worker processes; `join`: and wait for them (5 s each)."""
    for proc in worker_processes(collector):
        try:
            if not getattr(proc, "_closed", False) and proc.is_alive():
                proc.kill()
                if join:
                    proc.join(timeout=5)
        except ValueError:  # closed by TorchRL in the meantime: nothing left to kill
            pass


def shutdown_now(collector, raise_on_error: bool = True) -> None:
    """Shut a collector down without waiting long for workers that may be dead."""
    if worker_processes(collector):
        collector.shutdown(timeout=5, raise_on_error=raise_on_error)
    else:
        collector.shutdown()

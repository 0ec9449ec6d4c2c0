"""Stop requests for the training loop: SIGTERM (a scheduler's preemption, `timeout`) or Ctrl-C.

On one process the first such signal sets a flag; the loop finishes the step in flight, saves a checkpoint
at it and returns, so the rerun resumes from there instead of from the last `checkpoint_every` step. A
second Ctrl-C interrupts at once (the handler restores the previous one after the first signal).

On several processes every host must stop at the same step (a checkpoint save is collective), so the flag
is not used there: JAX's preemption sync manager (started by `jax.distributed.initialize`) turns a SIGTERM
into a step all hosts agree on, which `orbax.checkpoint.CheckpointManager.reached_preemption` reports.
"""
from __future__ import annotations

import signal
import threading

import jax

SIGNALS = (signal.SIGTERM, signal.SIGINT)


class StopRequest:
    """Context manager; `requested` turns True once one of SIGNALS arrives (single process, main thread)."""

    def __init__(self):
        self.requested = False
        self.signum: int | None = None
        self._previous: dict[int, object] = {}

    def _handle(self, signum, frame):
        del frame
        self.requested, self.signum = True, signum
        for s, h in self._previous.items():  # the next signal takes the default path (Ctrl-C twice = abort)
            signal.signal(s, h)
        self._previous = {}

    def __enter__(self) -> "StopRequest":
        # signal.signal works only in the main thread; several processes use the preemption sync manager.
        if jax.process_count() == 1 and threading.current_thread() is threading.main_thread():
            self._previous = {s: signal.signal(s, self._handle) for s in SIGNALS}
        return self

    def __exit__(self, *exc) -> None:
        for s, h in self._previous.items():
            signal.signal(s, h)
        self._previous = {}

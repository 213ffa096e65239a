"""What the companion asks of the operating system for its loop: garbage collection between ticks, a real-time
scheduling class, a CPU of its own. The ``[loop]`` table of a companion config (``qfc fly --priority``, ``--cpu``
override it).

- ``gc = "between_ticks"`` (default): after start-up every object is frozen (``gc.freeze``: the modules, numpy,
  numba's compiled kernels are never scanned again), automatic collection is switched off, and the loop collects
  right after it has sent a tick's answer, on the same generation thresholds the interpreter would use
  (:meth:`LoopRuntime.between_ticks`): a collection then runs in the slack before the next pose instead of
  inside a tick. ``"python"`` leaves the interpreter's automatic collection on.
- ``priority``: SCHED_FIFO priority 1-99 for the loop's process in a real-time flight (default
  ``REALTIME_PRIORITY``; 0: the normal time-sharing class). A lockstep flight has no deadline and always runs in
  the normal class. Needs CAP_SYS_NICE (or root); where the OS refuses, the loop runs in the normal class and
  says so once. Why it is on by default: at load 25-29 on 2 cores (other work), a real-time hover in the normal
  class flew away (10 m; the starved loop skipped most poses) in 2 of 2 half-second pose dropouts, while a 30 min
  real-time hover at priority 10 under the same load stayed within 0.68-0.71 m (tools/soak.py).
- ``cpu``: pin the process to this CPU (-1, the default: any). Where the OS refuses, as above.
"""

from __future__ import annotations

import gc
import os
from dataclasses import dataclass

from qfc.config import Section

GC_MODES = ("between_ticks", "python")
REALTIME_PRIORITY = 10  # SCHED_FIFO priority of a real-time loop (the companion's, the plant's) unless configured


@dataclass(frozen=True)
class LoopSettings:
    gc: str = "between_ticks"
    priority: int = REALTIME_PRIORITY
    cpu: int = -1

    @classmethod
    def from_config(cls, s: Section) -> LoopSettings:
        s.check_known({"gc", "priority", "cpu"})
        return cls(s.string("gc", "between_ticks", choices=GC_MODES),
                   s.integer("priority", REALTIME_PRIORITY, lo=0, hi=99), s.integer("cpu", -1, lo=-1))


class LoopRuntime:
    """Applies :class:`LoopSettings` for the duration of a loop (``enter``/``exit``) and collects garbage
    between ticks."""

    def __init__(self, settings: LoopSettings):
        self.s = settings
        self.notes: list[str] = []  # what was applied or refused, one line each
        self.collections = [0, 0, 0]  # collections run between ticks, per generation
        self._thresholds = gc.get_threshold()
        self._was_enabled = gc.isenabled()

    def enter(self, realtime: bool = True) -> None:
        """Apply the settings; the scheduling class only when ``realtime`` (a lockstep loop has no deadline)."""
        s = self.s
        if s.cpu >= 0:
            try:
                os.sched_setaffinity(0, {s.cpu})
                self.notes.append(f"pinned to CPU {s.cpu}")
            except (OSError, AttributeError, ValueError) as exc:
                self.notes.append(f"cpu {s.cpu} not available ({_why(exc)}); running on any CPU")
        if s.priority > 0 and realtime:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(s.priority))
                self.notes.append(f"SCHED_FIFO priority {s.priority}")
            except (OSError, AttributeError) as exc:
                self.notes.append(f"real-time priority {s.priority} refused ({_why(exc)}); normal scheduling")
        if s.gc == "between_ticks":
            gc.collect()
            gc.freeze()
            gc.disable()
            self.notes.append("garbage collected between ticks")

    def between_ticks(self) -> None:
        """Run the collections the interpreter would have run by now (generation thresholds), outside a tick."""
        if self.s.gc != "between_ticks":
            return
        counts = gc.get_count()
        if counts[0] <= self._thresholds[0]:
            return
        generation = 2 if counts[2] > self._thresholds[2] else 1 if counts[1] > self._thresholds[1] else 0
        gc.collect(generation)
        self.collections[generation] += 1

    def exit(self) -> None:
        if self.s.gc == "between_ticks":
            gc.unfreeze()
            if self._was_enabled:
                gc.enable()


def _why(exc: BaseException) -> str:
    return getattr(exc, "strerror", None) or str(exc) or type(exc).__name__

"""How doeflow's own processes set up the interpreter.

doeflow's processes (the ``doeflow`` command, its tracking process and its figure workers)
are short and import-heavy: SciPy, pandas, scikit-learn, matplotlib and MLflow leave a few
hundred thousand objects behind.  With CPython's default thresholds (a young-generation
collection every 700 net allocations of container objects) the cyclic garbage collector
walks them again and again while they load: about a third of the CPU of importing MLflow's
SQLAlchemy store.  Only processes doeflow starts call :func:`tune_collector`; importing
doeflow as a library leaves the interpreter's collector alone.
"""

from __future__ import annotations

import gc
import signal

__all__ = ["YOUNG_THRESHOLD", "tune_collector", "leave_interrupts_to_the_study"]

#: Net allocations of container objects between young-generation collections, in doeflow's
#: own processes (CPython's default is 700).  The older generations keep their default
#: ratios, so a full collection still comes, at 1/14 of the default rate.
YOUNG_THRESHOLD = 10_000


def tune_collector(freeze: bool = False) -> None:
    """Collect less often; with ``freeze``, also move every object alive now (the imported
    modules) out of the collector's view for good.

    Freezing suits a process's start, after its imports and before it forks workers (the
    children then share those pages instead of copying them when the collector marks
    them).
    """
    young, middle, old = gc.get_threshold()
    if young > 0:  # 0: the collector was switched off on purpose; leave it so
        gc.set_threshold(max(YOUNG_THRESHOLD, young), middle, old)
    if freeze:
        gc.freeze()


def leave_interrupts_to_the_study(end_on_sigterm: bool = False) -> None:
    """In a helper process the study forked (figure server and workers, simulation workers):
    leave Ctrl-C and SIGTERM to the study's own process.

    A terminal sends SIGINT to its whole foreground process group, and a service manager or
    ``kill -- -PGID`` sends SIGTERM to all of it.  A forked helper inherits the study's
    handlers, so it would raise KeyboardInterrupt wherever it is: it prints a traceback, and
    a helper that has workers of its own then waits for them forever while the study waits
    for it.  Here SIGINT is ignored; the study's process handles the signal and stops its
    helpers in order (and on Linux they die with it, however it ends).  SIGTERM is ignored
    too, or with ``end_on_sigterm`` ends this process at once, as by default (a simulation
    worker: an interrupted study need not wait for a long simulation to finish).
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL if end_on_sigterm else signal.SIG_IGN)

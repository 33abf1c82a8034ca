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
import threading
from contextlib import contextmanager
from typing import Iterator

__all__ = ["YOUNG_THRESHOLD", "tune_collector", "leave_interrupts_to_the_study", "signals_held",
           "release_held_signals", "note_interrupt", "clear_interrupt", "raise_if_interrupted", "interrupted",
           "quiet_cancelled_futures"]

#: The signals a study handles and its helper processes leave to it: Ctrl-C and SIGTERM.
STUDY_SIGNALS = (signal.SIGINT, signal.SIGTERM)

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
    release_held_signals()


def _can_hold() -> bool:
    """Signal masks apply here: the main thread, on a platform that has them."""
    return threading.current_thread() is threading.main_thread() and hasattr(signal, "pthread_sigmask")


@contextmanager
def signals_held() -> Iterator[None]:
    """Hold Ctrl-C and SIGTERM back in this thread while it starts helper processes; a
    signal that came meanwhile takes effect when the block ends.

    A terminal's Ctrl-C or a scheduler's SIGTERM reaches the whole process group, helper
    processes still starting included: an interpreter stopped in its start-up prints
    ``Fatal Python error`` and a traceback before it could leave the signal to the study.
    The signal mask is inherited by the threads started here and by the processes they
    start (through ``exec`` too), which call :func:`release_held_signals` once they have
    set their own dispositions.  Off the main thread, or without POSIX signal masks,
    nothing is held.
    """
    if not _can_hold():
        yield
        return
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, STUDY_SIGNALS)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)  # a held signal is delivered here


def release_held_signals(keep_pending_sigterm: bool = False) -> None:
    """In a helper started under :func:`signals_held`: unblock the study's signals, now that
    this process ignores them or may be ended by them (a pending one takes effect now).

    With ``keep_pending_sigterm``, a SIGTERM that came while the helper started, and would
    end it now, stays blocked: for a helper the study stops without SIGTERM (a Dask
    worker, which its nanny stops, killing it if need be), whose death now would only be
    noise.  A helper the study terminates must not keep it: SIGTERM could not end it then.
    A no-op in a process that holds nothing, off the main thread, or without POSIX signal
    masks.
    """
    if not _can_hold():
        return
    release = set(STUDY_SIGNALS)
    if (keep_pending_sigterm and signal.getsignal(signal.SIGTERM) is signal.SIG_DFL
            and signal.SIGTERM in signal.sigpending()):
        release.discard(signal.SIGTERM)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, release)


_interrupted = False


def note_interrupt() -> None:
    """Remember that the command was interrupted (its signal handler calls this, then raises
    KeyboardInterrupt).

    The KeyboardInterrupt can be lost: one raised while a library's compiled module loads
    (SciPy's, in the first second of ``doeflow run``) may come out as an ImportError that
    the library catches and retries.  :func:`raise_if_interrupted` raises it again at the
    next point that checks.
    """
    global _interrupted
    _interrupted = True


def clear_interrupt() -> None:
    """Forget an earlier interrupt (a command starting in the same process)."""
    global _interrupted
    _interrupted = False


def interrupted() -> bool:
    """Whether the command was interrupted: then any error it ends with is the interrupt's.

    Compiled code the signal handler's KeyboardInterrupt is raised in can put its own error
    in its place (NumPy's structured-array comparison gives a TypeError, "Cannot compare
    structured arrays ..."), which would end the study as a failure, not as interrupted.
    """
    return _interrupted


def raise_if_interrupted() -> None:
    """KeyboardInterrupt if the command was interrupted and the exception did not get through."""
    if _interrupted:
        raise KeyboardInterrupt


@contextmanager
def quiet_cancelled_futures() -> Iterator[None]:
    """Unprinted in the block: CPython's race gh-107219 (fixed in 3.12), a process pool's
    manager thread raising InvalidStateError as it marks broken a future that was cancelled
    (a pool whose workers are ended while it shuts down); other errors print."""
    from concurrent.futures import InvalidStateError, process

    previous = threading.excepthook
    threading.excepthook = lambda a: None if isinstance(a.thread, process._ExecutorManagerThread) and isinstance(  # noqa: SLF001
        a.exc_value, InvalidStateError) else previous(a)
    try:
        yield
    finally:
        threading.excepthook = previous

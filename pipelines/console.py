"""The ``doeflow`` console script.

A Ctrl-C or SIGTERM while the command's own modules load (its first few tenths of a second)
ends it as one during the command does, with ``doeflow: interrupted`` and exit code 130,
rather than with a traceback of the import it stopped.  This module imports nothing heavy
so that the window before it is a few milliseconds.
"""

from __future__ import annotations

import signal
import sys

__all__ = ["console"]


def _interrupt(signum, frame):  # noqa: ARG001 - signal handler signature
    raise KeyboardInterrupt


def console() -> int:
    """Load the command line (:mod:`doeflow.pipelines.cli`) and run it; its exit code."""
    if signal.getsignal(signal.SIGTERM) is signal.SIG_DFL:
        signal.signal(signal.SIGTERM, _interrupt)  # the command line installs its own
    try:
        from doeflow.pipelines.cli import console as run
    except KeyboardInterrupt:
        print("doeflow: interrupted", file=sys.stderr)
        return 130
    return run()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(console())

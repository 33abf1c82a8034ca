"""What every ``doeflow`` command shares: the parser class, the command table, flag helpers."""

from __future__ import annotations

import argparse
from typing import Any, Callable, Sequence

from doeflow.errors import ConfigError

__all__ = ["COMMANDS", "Parser", "command", "assignments"]

COMMANDS: dict[str, Callable[[argparse.Namespace], int]] = {}


class Parser(argparse.ArgumentParser):
    """argparse with one-line errors and exit code 2 (argparse's own code for bad usage)."""

    def error(self, message: str) -> None:  # type: ignore[override]
        raise ConfigError(f"{self.prog}: {message}")


def command(name: str):
    """Register ``fn(args) -> exit code`` as the command ``name``."""

    def decorate(fn):
        COMMANDS[name] = fn
        return fn

    return decorate


def assignments(items: Sequence[str], flag: str) -> dict[str, Any]:
    """``NAME=VALUE`` flags as a dict; a name given twice is an error."""
    from doeflow.validation import parse_assignment

    out: dict[str, Any] = {}
    for item in items:
        name, value = parse_assignment(item, flag)
        if name in out:
            raise ConfigError(f"{flag} {name}: given twice")
        out[name] = value
    return out

"""A tiny name -> class registry shared by every package.

Each package keeps one :class:`Registry` (``doe.GENERATORS``, ``simulators.MODELS``,
``surrogates.SURROGATES``, ``optimizers.METHODS``); an unknown name fails with a message
that lists the valid names.
"""

from __future__ import annotations

import difflib
from typing import TypeVar

from doeflow.errors import ConfigError

T = TypeVar("T")

__all__ = ["Registry", "unknown_choice"]


def unknown_choice(field: str, value: object, choices: list[str] | tuple[str, ...]) -> ConfigError:
    """Build the standard error for a value outside a set of choices.

    Parameters
    ----------
    field : str
        What the value was given for, e.g. ``"doe.kind"`` or ``"--layout"``.
    value : object
        The offending value.
    choices : sequence of str
        The valid values, listed in the message.
    """
    same_but_case = [c for c in choices if c.casefold() == str(value).casefold()]
    close = same_but_case or difflib.get_close_matches(str(value), list(choices), n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    return ConfigError(f"{field}: unknown value {value!r}{hint}; valid: {', '.join(choices)}")


class Registry(dict[str, type]):
    """A ``dict[str, type]`` whose lookups fail with the list of valid names.

    Parameters
    ----------
    kind : str
        What the registry holds, used in error messages (``"DOE kind"``).
    """

    def __init__(self, kind: str) -> None:
        super().__init__()
        self.kind = kind

    def register(self, name: str):
        """Class decorator: ``@GENERATORS.register("lhs")``."""

        def decorate(cls: type[T]) -> type[T]:
            if name in self:
                raise ValueError(f"{self.kind} {name!r} is registered twice")
            self[name] = cls
            cls.name = name  # type: ignore[attr-defined]
            return cls

        return decorate

    def lookup(self, name: str, field: str | None = None) -> type:
        """Return the class registered as ``name`` or raise :class:`ConfigError`."""
        try:
            return self[name]
        except KeyError:
            raise unknown_choice(field or self.kind, name, sorted(self)) from None

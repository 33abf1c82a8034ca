"""Validation helpers for frozen configuration dataclasses.

Configuration objects are frozen dataclasses validated on construction.  Their
``__post_init__`` raises :class:`FieldError` naming the field; :func:`from_mapping`
builds one from a TOML table or CLI ``NAME=VALUE`` pairs, rejects unknown keys (with a
"did you mean" hint), converts types from the annotations and prefixes the path, so a
message reads ``simulator.road.height: must be finite``.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import typing
from typing import Any, Callable, Iterable, Mapping, TypeVar

from doeflow.errors import ConfigError
from doeflow.registry import unknown_choice

__all__ = [
    "FieldError",
    "join_path",
    "check_keys",
    "as_float",
    "as_int",
    "as_bool",
    "as_str",
    "as_choice",
    "from_mapping",
    "parse_assignment",
    "parse_scalar",
    "setting",
    "choices_of",
    "keyed_item",
    "dynamic_tables",
]

T = TypeVar("T")


class FieldError(ConfigError):
    """A bad value for one field; :func:`from_mapping` adds the path in front."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.detail = message


def join_path(path: str, key: str) -> str:
    """``simulator.road`` + ``height`` -> ``simulator.road.height``; flags join with a space."""
    if not path:
        return key
    if path.startswith("--"):
        return f"{path} {key}"
    return f"{path}.{key}"


def check_keys(data: Mapping[str, Any], allowed: Iterable[str], path: str) -> None:
    """Raise for the first key of ``data`` that is not in ``allowed``."""
    allowed = list(allowed)
    for key in data:
        if key not in allowed:
            close = difflib.get_close_matches(str(key), allowed, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            value = data[key]
            if "params" in allowed and isinstance(value, (int, float)) and not isinstance(value, bool):
                # A number beside a params table is most likely a parameter given one level up.
                where = f"a parameter's value belongs in {join_path(path, 'params')}: {key} = {value!r}"
                hint = f" (did you mean {close[0]!r}? {where})" if close else f" ({where})"
            valid = ", ".join(allowed) if allowed else "none"
            raise ConfigError(f"{join_path(path, str(key))}: unknown key{hint}; valid keys: {valid}")


def as_float(
    value: Any,
    path: str,
    *,
    minimum: float | None = None,
    exclusive_minimum: float | None = None,
    maximum: float | None = None,
) -> float:
    """A finite float within the given bounds."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{path}: expected a number, got {value!r}")
    number = float(value)
    if not math.isfinite(number):
        raise ConfigError(f"{path}: must be finite, got {value!r}")
    if minimum is not None and number < minimum:
        raise ConfigError(f"{path}: must be >= {minimum:g}, got {number:g}")
    if exclusive_minimum is not None and number <= exclusive_minimum:
        raise ConfigError(f"{path}: must be > {exclusive_minimum:g}, got {number:g}")
    if maximum is not None and number > maximum:
        raise ConfigError(f"{path}: must be <= {maximum:g}, got {number:g}")
    return number


def as_int(value: Any, path: str, *, minimum: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        else:
            raise ConfigError(f"{path}: expected an integer, got {value!r}")
    if minimum is not None and value < minimum:
        raise ConfigError(f"{path}: must be >= {minimum}, got {value}")
    return int(value)


def as_bool(value: Any, path: str) -> bool:
    if not isinstance(value, bool):
        raise ConfigError(f"{path}: expected true or false, got {value!r}")
    return value


def as_str(value: Any, path: str) -> str:
    if not isinstance(value, str):
        raise ConfigError(f"{path}: expected a string, got {value!r}")
    return value


def as_choice(value: Any, path: str, choices: Iterable[str]) -> str:
    choices = list(choices)
    if value not in choices:
        raise unknown_choice(path, value, choices)
    return value


def setting(
    default: Any = dataclasses.MISSING,
    *,
    doc: str = "",
    minimum: float | None = None,
    exclusive_minimum: float | None = None,
    maximum: float | None = None,
    choices: Iterable[str] | Callable[[], Iterable[str]] | None = None,
    default_factory: Any = dataclasses.MISSING,
    required_hint: str = "",
    check: bool = True,
) -> Any:
    """A dataclass field with what the config schema needs to know about it.

    Parameters
    ----------
    default, default_factory
        As for :func:`dataclasses.field`; a field with neither is required.
    doc : str
        One line for the README's study-file table and the JSON Schema.
    minimum, exclusive_minimum, maximum : float, optional
        Bounds of a number (of each number, for a list of numbers).
    choices : sequence of str, or a callable returning one
        Allowed values (of each item, for a list).  A callable is evaluated when a value
        is checked, so a registry's names are listed as they are then (plug-ins included).
    required_hint : str
        Appended to the "required" error (what the field is for).
    check : bool
        False where the value is checked by what it configures (a DOE generator's options
        are checked by the generator, naming the field): the bounds and choices are then
        only documented (README table, JSON Schema), not checked twice.
    """
    metadata = {
        "doc": doc, "minimum": minimum, "exclusive_minimum": exclusive_minimum, "maximum": maximum,
        "choices": choices, "required_hint": required_hint, "check": check,
    }
    return dataclasses.field(default=default, default_factory=default_factory, metadata=metadata)


def choices_of(meta: Mapping[str, Any]) -> list[str] | None:
    """The allowed values a field's metadata names (None when any value is allowed)."""
    choices = meta.get("choices")
    if choices is None:
        return None
    return list(choices() if callable(choices) else choices)


def _check_meta(value: Any, meta: Mapping[str, Any], path: str) -> Any:
    """Apply a field's bounds and choices to a converted value (each item of a tuple)."""
    if not meta or value is None or not meta.get("check", True):
        return value
    if isinstance(value, tuple):
        for item in value:
            _check_meta(item, meta, path)
        return value
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        as_float(value, path, minimum=meta.get("minimum"), exclusive_minimum=meta.get("exclusive_minimum"),
                 maximum=meta.get("maximum"))
    choices = choices_of(meta)
    if choices is not None and isinstance(value, str):
        as_choice(value, path, choices)
    return value


def _convert(annotation: Any, value: Any, path: str) -> Any:
    origin = typing.get_origin(annotation)
    if dataclasses.is_dataclass(annotation):
        return from_mapping(annotation, value, path)
    if origin is tuple:
        args = typing.get_args(annotation)
        if isinstance(value, str) or not isinstance(value, (list, tuple)):
            raise ConfigError(f"{path}: expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{path}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{path}: expected {len(args)} values, got {len(value)}")
        return tuple(_convert(a, v, f"{path}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
    if origin in (dict, Mapping, typing.get_origin(Mapping[str, Any])):
        if not isinstance(value, Mapping):
            raise ConfigError(f"{path}: expected a table, got {value!r}")
        args = typing.get_args(annotation)
        item = args[1] if len(args) == 2 else Any
        if dataclasses.is_dataclass(item) and keyed_item(item):
            # Tables by name ([objectives.NAME], [factors] k = {...}): the key is a field.
            return {str(k): from_mapping(item, v, join_path(path, str(k)), **{keyed_item(item): str(k)})
                    for k, v in value.items()}
        return {str(k): _convert(item, v, join_path(path, str(k))) for k, v in value.items()}
    if origin is typing.Union or origin is getattr(__import__("types"), "UnionType", None):
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        if value is None:
            return None
        if len(args) == 1:
            return _convert(args[0], value, path)
        errors = []
        for arg in args:  # first alternative that accepts the value
            try:
                return _convert(arg, value, path)
            except ConfigError as exc:
                errors.append((arg, exc))
        # Report the alternative of the value's own kind (a string against a Literal, ...).
        for arg, exc in errors:
            if isinstance(value, str) == (arg is str or typing.get_origin(arg) is typing.Literal):
                raise exc
        raise errors[0][1]
    if origin is typing.Literal:
        return as_choice(value, path, typing.get_args(annotation))
    if annotation is float:
        return as_float(value, path)
    if annotation is int:
        return as_int(value, path)
    if annotation is bool:
        return as_bool(value, path)
    if annotation is str:
        return as_str(value, path)
    return value


def keyed_item(cls: type) -> str | None:
    """The field of ``cls`` filled from its table's key (``key_field``), if any."""
    return getattr(cls, "key_field", None)


def dynamic_tables(cls: type) -> dict[str, type]:
    """Sub-tables ``cls`` takes by registered name (``table_types()``), e.g. one per surrogate kind."""
    types_ = getattr(cls, "table_types", None)
    return dict(types_()) if callable(types_) else {}


def from_mapping(cls: type[T], data: Mapping[str, Any], path: str, **extra: Any) -> T:
    """Build the frozen dataclass ``cls`` from ``data``, validating every key.

    Parameters
    ----------
    cls : dataclass type
    data : mapping
        Keys must be fields of ``cls`` (other than those given in ``extra``).
    path : str
        Where ``data`` came from (``simulator.road`` or ``--road-set``).
    extra
        Fields set by the caller rather than the user.
    """
    if not isinstance(data, Mapping):
        raise ConfigError(f"{path}: expected a table, got {data!r}")
    # ``field_aliases`` maps a user-facing key to a field whose name is a Python keyword
    # or would shadow one (``class`` -> ``road_class``).
    aliases: dict[str, str] = dict(getattr(cls, "field_aliases", {}))
    external = {internal: key for key, internal in aliases.items()}
    dynamic_field = getattr(cls, "dynamic_field", None)
    tables = dynamic_tables(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)
              if f.init and f.name not in extra and f.name != dynamic_field}
    allowed = [external.get(name, name) for name in fields if not name.startswith("_")] + list(tables)
    check_keys(data, allowed, path)
    hints = typing.get_type_hints(cls)
    kwargs: dict[str, Any] = {}
    if dynamic_field:
        # Every registered sub-table, given or not (defaults for those left out).
        kwargs[dynamic_field] = {
            name: from_mapping(item, data.get(name, {}), join_path(path, name)) for name, item in tables.items()
        }
    for key, value in data.items():
        if key in tables:
            continue
        name = aliases.get(key, key)
        where = join_path(path, key)
        kwargs[name] = _check_meta(_convert(hints.get(name, Any), value, where), fields[name].metadata, where)
    for name, f in fields.items():
        if name in kwargs or name.startswith("_"):
            continue
        if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            hint = f.metadata.get("required_hint", "")
            raise ConfigError(f"{join_path(path, external.get(name, name))}: required" + (f" ({hint})" if hint else ""))
    try:
        return cls(**kwargs, **extra)
    except FieldError as exc:
        raise ConfigError(f"{join_path(path, exc.field) if exc.field else path}: {exc.detail}") from None


def parse_scalar(text: str) -> Any:
    """A CLI value: int, float, true/false, or the string itself."""
    lowered = text.strip().lower()
    if lowered in ("true", "false"):
        return lowered == "true"
    try:
        return int(text)
    except ValueError:
        pass
    try:
        return float(text)
    except ValueError:
        return text


def parse_assignment(text: str, flag: str) -> tuple[str, Any]:
    """``NAME=VALUE`` from a CLI flag such as ``--set``."""
    if "=" not in text:
        raise ConfigError(f"{flag}: expected NAME=VALUE, got {text!r}")
    name, _, value = text.partition("=")
    name = name.strip()
    if not name:
        raise ConfigError(f"{flag}: expected NAME=VALUE, got {text!r}")
    return name, parse_scalar(value)

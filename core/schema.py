"""The config schema, read off the frozen dataclasses that declare it.

Every section of a study file is declared once, as a frozen dataclass whose fields carry
their documentation, bounds and choices (:func:`doeflow.validation.setting`).  From those
declarations come the validation (:func:`doeflow.validation.from_mapping`), a JSON Schema
(:func:`json_schema`, printed by ``doeflow schema``) and the README's study-file table
(:func:`markdown_table`).
"""

from __future__ import annotations

import dataclasses
import types
import typing
from typing import Any, Iterator, Mapping

from doeflow.validation import choices_of, dynamic_tables, keyed_item

__all__ = ["json_schema", "field_rows", "markdown_table"]

_JSON_TYPES = {float: "number", int: "integer", bool: "boolean", str: "string"}


def _is_union(annotation: Any) -> bool:
    return typing.get_origin(annotation) in (typing.Union, types.UnionType)


def _apply_meta(schema: dict[str, Any], meta: Mapping[str, Any]) -> dict[str, Any]:
    target = schema.get("items", schema) if schema.get("type") == "array" else schema
    for key, name in (("minimum", "minimum"), ("exclusive_minimum", "exclusiveMinimum"), ("maximum", "maximum")):
        if meta.get(key) is not None and target.get("type") in ("number", "integer"):
            target[name] = meta[key]
    choices = choices_of(meta)
    if choices is not None and target.get("type") == "string":
        target["enum"] = choices
    return schema


def _type_schema(annotation: Any, meta: Mapping[str, Any], defs: dict[str, Any]) -> dict[str, Any]:
    origin = typing.get_origin(annotation)
    if annotation is Any:
        return {}
    if dataclasses.is_dataclass(annotation):
        name = annotation.__name__
        if name not in defs:
            defs[name] = {}  # placeholder against recursion
            defs[name] = _object_schema(annotation, defs)
        return {"$ref": f"#/$defs/{name}"}
    if _is_union(annotation):
        options = [a for a in typing.get_args(annotation) if a is not type(None)]
        parts = [_apply_meta(_type_schema(a, meta, defs), meta) for a in options]
        if len(parts) == 1:
            return parts[0]
        return {"anyOf": parts}
    if origin is typing.Literal:
        return {"type": "string", "enum": list(typing.get_args(annotation))}
    if origin is tuple:
        args = typing.get_args(annotation)
        item = args[0] if len(args) == 2 and args[1] is Ellipsis else Any
        out = {"type": "array", "items": _type_schema(item, meta, defs)}
        if len(args) != 2 or args[1] is not Ellipsis:
            out["minItems"] = out["maxItems"] = len(args)
        return _apply_meta(out, meta)
    if origin in (dict, Mapping, typing.get_origin(Mapping[str, Any])):
        args = typing.get_args(annotation)
        item = args[1] if len(args) == 2 else Any
        return {"type": "object", "additionalProperties": _type_schema(item, meta, defs) or True}
    if annotation in _JSON_TYPES:
        return _apply_meta({"type": _JSON_TYPES[annotation]}, meta)
    return {}


def _fields(cls: type) -> list[dataclasses.Field]:
    aliases = {internal: key for key, internal in getattr(cls, "field_aliases", {}).items()}
    out = []
    for f in dataclasses.fields(cls):
        if not f.init or f.name.startswith("_") or f.metadata.get("internal"):
            continue
        if f.name == keyed_item(cls) or f.name == getattr(cls, "dynamic_field", None):
            continue
        out.append((aliases.get(f.name, f.name), f))
    return out


def _object_schema(cls: type, defs: dict[str, Any]) -> dict[str, Any]:
    hints = typing.get_type_hints(cls)
    properties: dict[str, Any] = {}
    required = []
    for key, f in _fields(cls):
        schema = _type_schema(hints.get(f.name, Any), f.metadata, defs)
        if f.metadata.get("doc"):
            schema = {**schema, "description": f.metadata["doc"]}
        properties[key] = schema
        if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            required.append(key)
    for key, item in dynamic_tables(cls).items():
        properties[key] = _type_schema(item, {}, defs)
    out: dict[str, Any] = {"type": "object", "properties": properties, "additionalProperties": False}
    if cls.__doc__:
        out["description"] = cls.__doc__.strip().splitlines()[0]
    if required:
        out["required"] = required
    return out


def json_schema(cls: type, title: str = "") -> dict[str, Any]:
    """The JSON Schema (draft 2020-12) of the dataclass ``cls`` and everything it contains."""
    defs: dict[str, Any] = {}
    root = _object_schema(cls, defs)
    out = {"$schema": "https://json-schema.org/draft/2020-12/schema", **({"title": title} if title else {}), **root}
    if defs:
        out["$defs"] = defs
    return out


def _type_name(annotation: Any) -> str:
    origin = typing.get_origin(annotation)
    if annotation is Any:
        return "any"
    if dataclasses.is_dataclass(annotation):
        return "table"
    if _is_union(annotation):
        return " or ".join(_type_name(a) for a in typing.get_args(annotation) if a is not type(None))
    if origin is typing.Literal:
        return "string"
    if origin is tuple:
        args = typing.get_args(annotation)
        return f"list of {_type_name(args[0])}" if args else "list"
    if origin in (dict, Mapping, typing.get_origin(Mapping[str, Any])):
        args = typing.get_args(annotation)
        return f"table of {_type_name(args[1])}" if len(args) == 2 and args[1] is not Any else "table"
    return {float: "number", int: "integer", bool: "boolean", str: "string"}.get(annotation, str(annotation))


def _default_text(f: dataclasses.Field) -> str:
    if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
        return "required"
    value = f.default if f.default is not dataclasses.MISSING else f.default_factory()
    if dataclasses.is_dataclass(value) or value is None or value == {} or value == ():
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, tuple):
        return "[" + ", ".join(f'"{v}"' if isinstance(v, str) else str(v) for v in value) + "]"
    return f"{value:g}" if isinstance(value, float) else str(value)


def field_rows(cls: type, prefix: str = "") -> Iterator[tuple[str, str, str, str]]:
    """``(key, type, default, description)`` for every key, nested tables flattened."""
    hints = typing.get_type_hints(cls)
    for key, f in _fields(cls):
        annotation = hints.get(f.name, Any)
        path = f"{prefix}.{key}" if prefix else key
        nested = _nested_class(annotation)
        doc = f.metadata.get("doc", "")
        choices = choices_of(f.metadata) or _literal_choices(annotation)
        if choices:
            doc = (doc + "; " if doc else "") + "one of " + ", ".join(f"`{c}`" for c in choices)
        if nested is not None:
            if _is_mapping(annotation):
                kind, label = "tables by name", f"{path}.NAME"
            elif typing.get_origin(annotation) is tuple:
                kind, label = "list of tables", f"{path}[]"
            else:
                kind, label = "table", path
            yield label, kind, "required" if _default_text(f) == "required" else "", doc or (nested.__doc__ or "").strip().splitlines()[0]
            yield from field_rows(nested, label)
        else:
            yield path, _type_name(annotation), _default_text(f), doc
    for key, item in dynamic_tables(cls).items():
        path = f"{prefix}.{key}" if prefix else key
        yield path, "table", "", (item.__doc__ or "").strip().splitlines()[0]
        yield from field_rows(item, path)


def _literal_choices(annotation: Any) -> list[str] | None:
    if typing.get_origin(annotation) is typing.Literal:
        return list(typing.get_args(annotation))
    if _is_union(annotation):
        for arg in typing.get_args(annotation):
            found = _literal_choices(arg)
            if found:
                return found
    return None


def _is_mapping(annotation: Any) -> bool:
    return typing.get_origin(annotation) in (dict, Mapping, typing.get_origin(Mapping[str, Any]))


def _nested_class(annotation: Any) -> type | None:
    """The dataclass a field holds (directly, optionally, in a list or by name), if any."""
    if dataclasses.is_dataclass(annotation):
        return annotation
    args = typing.get_args(annotation)
    if _is_union(annotation):
        found = [a for a in args if dataclasses.is_dataclass(a)]
        return found[0] if found else None
    if typing.get_origin(annotation) is tuple and args and dataclasses.is_dataclass(args[0]):
        return args[0]
    if _is_mapping(annotation) and len(args) == 2 and dataclasses.is_dataclass(args[1]):
        return args[1]
    return None


def markdown_table(cls: type) -> str:
    """The README's study-file table."""
    lines = ["| key | type | default | meaning |", "| --- | --- | --- | --- |"]
    for key, kind, default, doc in field_rows(cls):
        cell = doc.replace("|", "\\|")
        lines.append(f"| `{key}` | {kind} | {('`' + default + '`') if default and default != 'required' else default} | {cell} |")
    return "\n".join(lines)

"""pydantic errors -> ``file:line: key.path: message``, for every YAML schema of the project.

A schema (the mission file, the link emulator's configuration) is a tree of strict, frozen
pydantic models validated against the plain data of a :class:`Document`.
:func:`schema_issues` turns each error of a ``ValidationError`` into one plain-language
line located at the key path it belongs to (a missing key at its parent's line, an unknown
key at its own). :func:`fail` and :func:`quantity` are the two helpers a schema needs to
raise such errors itself.

This module imports no package of the project above the YAML source and the units.
"""

from __future__ import annotations

import difflib
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from types import UnionType
from typing import Annotated, Union, get_args, get_origin

from pydantic import BaseModel, BeforeValidator, ValidationError
from pydantic_core import ErrorDetails, PydanticCustomError

from fcbase.units import Dimension, QuantityError, parse_quantity
from fcbase.yamlsource import Index, KeyPath, show

__all__ = ["fail", "quantity", "schema_issues"]


def fail(kind: str, message: str) -> PydanticCustomError:
    """An error whose ``message`` is kept verbatim (pydantic would format braces in it)."""
    return PydanticCustomError(kind, "{message}", {"message": message})


def quantity(dimension: Dimension, *, allow_inf: bool = False) -> BeforeValidator:
    """A validator reading ``dimension`` in SI or with a unit; ``None`` passes (optional keys)."""

    def parse(value: object) -> object:
        if value is None:
            return None
        try:
            return parse_quantity(value, dimension, allow_inf=allow_inf)
        except QuantityError as exc:
            raise fail("quantity", str(exc)) from None

    return BeforeValidator(parse)


_MISSING = object()
_DISCRIMINATOR = "model"
_NOUNS = {
    "float_type": "a number",
    "int_type": "an integer",
    "int_from_float": "an integer",
    "string_type": "a string",
    "bool_type": "true or false",
    "tuple_type": "a list",
    "list_type": "a list",
    "dict_type": "a mapping",
    "model_type": "a mapping",
    "model_attributes_type": "a mapping",
}
_COMPARISONS = {
    "greater_than": ("gt", ">"),
    "greater_than_equal": ("ge", ">="),
    "less_than": ("lt", "<"),
    "less_than_equal": ("le", "<="),
}


@dataclass
class _Where:
    """Where a pydantic ``loc`` lands in the document, and what the schema expected there."""

    path: KeyPath
    value: object
    parent_type: object
    parent_value: object
    key_error: bool
    value_type: object = None
    """The schema's type of ``value`` (a union's tags name the models it accepts)."""


def _unwrap(tp: object) -> object:
    """Strip ``Annotated`` and ``X | None`` down to the type that validates a present value."""
    while True:
        if get_origin(tp) is Annotated:
            tp = get_args(tp)[0]
        elif get_origin(tp) in (Union, UnionType) and type(None) in get_args(tp):
            rest = [a for a in get_args(tp) if a is not type(None)]
            tp = rest[0] if len(rest) == 1 else Union[tuple(rest)]  # noqa: UP007
        else:
            return tp


def _union_member(tp: object, tag: object) -> object | None:
    """The member of a discriminated union of models selected by ``tag``, if ``tp`` is one."""
    if get_origin(tp) not in (Union, UnionType):
        return None
    for member in get_args(tp):
        field = getattr(member, "model_fields", {}).get(_DISCRIMINATOR)
        if field is not None and tag in get_args(field.annotation):
            return member
    return None


def _child_type(tp: object, part: object) -> object:
    if isinstance(tp, type) and issubclass(tp, BaseModel):
        field = tp.model_fields.get(part) if isinstance(part, str) else None
        return field.annotation if field is not None else None
    if get_origin(tp) is dict:
        return get_args(tp)[1]
    if get_origin(tp) is tuple:
        args = get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return args[0]
        return args[part] if isinstance(part, int) and part < len(args) else None
    return None


def _original_key(data: dict[object, object], part: int | str) -> object:
    """The data key pydantic stringified into ``part`` (a ``null`` or date key), else ``part``."""
    if part in data:
        return part
    for key in data:
        if not isinstance(key, str) and part in (str(key), repr(key)):
            return key
    return part


def _locate(data: object, loc: tuple[int | str, ...], root: object) -> _Where:
    """Walk ``loc`` through the data and the schema together.

    pydantic's ``loc`` mixes data keys with its own labels (a union's tag, ``[key]``); only
    the parts present in the data become the key path. A final part that is absent from a
    mapping or list is a missing key (or list item).
    """
    path: list[object] = []
    tp: object = root
    parent_type: object = None
    parent_value: object = _MISSING
    key_error = False
    for i, label in enumerate(loc):
        tp = _unwrap(tp)
        member = _union_member(tp, label)
        if member is not None:
            tp = member
            continue
        if label == "[key]":
            key_error = True
            continue
        part = _original_key(data, label) if isinstance(data, dict) else label
        present = (isinstance(data, dict) and part in data) or (
            isinstance(data, tuple) and isinstance(part, int) and 0 <= part < len(data)
        )
        if not present and (i < len(loc) - 1 or not isinstance(data, dict | tuple)):
            continue  # pydantic's own label, or a key of what a shorthand (``10 ms``) became
        parent_type, parent_value = tp, data
        path.append(Index(part) if isinstance(data, tuple) else part)
        data = data[part] if present else _MISSING  # type: ignore[index]
        tp = _child_type(tp, part)
    return _Where(tuple(path), data, _unwrap(parent_type), parent_value, key_error, _unwrap(tp))


def _expected_keys(model: object) -> list[str]:
    if isinstance(model, type) and issubclass(model, BaseModel):
        return list(model.model_fields)
    return []


def _unknown_key(key: object, model: object) -> str:
    expected = _expected_keys(model)
    hint = ""
    if isinstance(key, str):
        close = difflib.get_close_matches(key, expected, n=1)
        hint = f"did you mean '{close[0]}'? " if close else ""
    return f"unknown key {show(key)} ({hint}expected one of: {', '.join(expected)})"


def _message(err: ErrorDetails, where: _Where) -> tuple[KeyPath, str]:  # noqa: PLR0911
    """A plain-language message for one pydantic error, and the key path it belongs to."""
    kind, ctx = err["type"], err.get("ctx") or {}
    value = err["input"] if where.value is _MISSING else where.value
    path, key = where.path, where.path[-1] if where.path else None
    if kind in ("extra_forbidden", "invalid_key"):
        return path, _unknown_key(key, where.parent_type)
    if where.key_error:
        noun = _NOUNS.get(kind)
        detail = f"expected {noun} as key" if noun else err["msg"]
        return path, f"invalid key {show(key)}: {detail}"
    if kind == "missing" and isinstance(where.parent_value, tuple):
        want = len(get_args(where.parent_type)) or "more"
        return path[:-1], f"expected {want} items, got {len(where.parent_value)}"
    if kind == "missing":
        return path, f"missing required key '{key}'"
    if kind == "union_tag_not_found":
        tags = ", ".join(_tags(where.value_type))
        return (*path, _DISCRIMINATOR), f"missing required key '{_DISCRIMINATOR}' (one of: {tags})"
    if kind == "union_tag_invalid":
        tags = ", ".join(_tags(where.value_type))
        return (*path, _DISCRIMINATOR), (
            f"unknown {_DISCRIMINATOR} {show(ctx.get('tag'))} (expected one of: {tags})"
        )
    if kind in _NOUNS:
        return path, f"expected {_NOUNS[kind]}, got {show(value)}"
    if kind == "literal_error":
        return path, f"expected {ctx.get('expected')}, got {show(value)}"
    if kind in _COMPARISONS:
        name, symbol = _COMPARISONS[kind]
        limit = ctx.get(name)
        limit_text = f"{limit:g}" if isinstance(limit, int | float) else show(limit)
        return path, f"must be {symbol} {limit_text}, got {show(value)}"
    if kind == "too_long" and ctx.get("field_type") == "Tuple":
        return path, f"expected {ctx.get('max_length')} items, got {ctx.get('actual_length')}"
    if kind in ("too_short", "too_long"):
        bound = "at least" if kind == "too_short" else "at most"
        limit = ctx.get("min_length", ctx.get("max_length"))
        return path, f"must have {bound} {limit} item(s), got {ctx.get('actual_length')}"
    if kind == "string_too_short":
        return path, "must not be empty"
    if kind == "finite_number":
        return path, f"must be a finite number, got {show(value)}"
    return path, err["msg"].removeprefix("Value error, ")


def schema_issues(
    exc: ValidationError,
    data: object,
    root: type[BaseModel],
    issue: Callable[[KeyPath, str], str],
) -> list[str]:
    """One line per error of ``exc`` (duplicates dropped, pydantic's order kept).

    Args:
        exc: what ``root.model_validate(data)`` raised.
        data: the validated data (dicts, tuples and scalars, as a :class:`Document` holds).
        root: the schema's top-level model.
        issue: formats an issue at a key path, e.g. :meth:`Document.issue`.
    """
    issues: dict[str, None] = {}
    for err in exc.errors():
        path, message = _message(err, _locate(data, err["loc"], root))
        issues[issue(path, message)] = None
    return list(issues)


def _tags(tp: object) -> Iterable[str]:
    """The tags of a discriminated union of models (``model: ...``), in declaration order."""
    for member in get_args(tp) if get_origin(tp) in (Union, UnionType) else ():
        field = getattr(member, "model_fields", {}).get(_DISCRIMINATOR)
        if field is not None:
            yield from (str(t) for t in get_args(field.annotation))

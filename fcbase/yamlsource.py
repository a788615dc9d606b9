"""YAML text -> plain Python values, with the line of every key path kept for error messages.

PyYAML's loaders throw line numbers away and let a duplicate key silently win, so the
document is composed into nodes (SafeLoader rules) and converted here: mappings become
dicts, sequences become tuples (the schema is strict and frozen), scalars are built by
the safe constructor. Booleans and floats follow YAML 1.2 (see :class:`_Loader`).
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import yaml
from yaml.nodes import MappingNode, Node, ScalarNode, SequenceNode

from fcbase.errors import MissionError

_BOOL_TAG = "tag:yaml.org,2002:bool"
_FLOAT_TAG = "tag:yaml.org,2002:float"
_MAP_TAG = "tag:yaml.org,2002:map"
_SEQ_TAG = "tag:yaml.org,2002:seq"
_MERGE_TAG = "tag:yaml.org,2002:merge"
MAX_NODES = 50_000
"""Bound on the values of a document once its aliases are expanded (the paper's mission has
about 300), so a few nested aliases cannot expand into gigabytes (a "billion laughs")."""
MAX_ALIASES = 100
"""Bound on alias references (``*name``) in a document."""
MAX_DEPTH = 32
"""Bound on the nesting of mappings and lists (a mission needs 5)."""


class _Loader(yaml.SafeLoader):
    """SafeLoader with YAML 1.2 booleans and floats.

    Only ``true``/``false`` are booleans (YAML 1.1 also reads ``on``/``off``/``yes``/``no``,
    which would turn ``projection: off`` into ``False``), and ``1e-3`` is a float.
    """


_Loader.yaml_implicit_resolvers = {
    first: [(tag, rx) for tag, rx in resolvers if tag not in (_BOOL_TAG, _FLOAT_TAG)]
    for first, resolvers in yaml.SafeLoader.yaml_implicit_resolvers.items()
}
_Loader.add_implicit_resolver(
    _BOOL_TAG, re.compile(r"^(?:true|True|TRUE|false|False|FALSE)$"), list("tTfF")
)
_Loader.add_implicit_resolver(
    _FLOAT_TAG,
    re.compile(
        r"""^(?:[-+]?[0-9][0-9_]*(?:\.[0-9_]*)?(?:[eE][-+]?[0-9]+)?
        |[-+]?\.[0-9][0-9_]*(?:[eE][-+]?[0-9]+)?
        |[-+]?\.(?:inf|Inf|INF)
        |\.(?:nan|NaN|NAN))$""",
        re.VERBOSE,
    ),
    list("-+0123456789."),
)


_EventLoader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
"""libyaml's parser where PyYAML has it: the pre-scan is 10x faster and yields the same events."""


class Index(int):
    """A list position inside a key path; shown as ``[i]`` where a mapping key is ``.key``."""

    __slots__ = ()


KeyPath = tuple[object, ...]
"""Mapping keys and :class:`Index` items from the root: ``("fleet", "vehicles", Index(2))``."""

ROOT_LABEL = "(top level)"


def format_path(path: KeyPath) -> str:
    """``("fleet", "vehicles", Index(2), "speed")`` -> ``fleet.vehicles[2].speed``."""
    parts: list[str] = []
    for part in path:
        if isinstance(part, Index):
            parts.append(f"[{int(part)}]")
        else:
            key = part if isinstance(part, str) else _scalar(part)
            parts.append(f".{key}" if parts else key)
    return "".join(parts) or ROOT_LABEL


def show(value: object, limit: int = 60) -> str:
    """``value`` as it would be written in YAML flow style, shortened for a message."""
    text = _flow(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _flow(value: object) -> str:
    if isinstance(value, tuple | list):
        return "[" + ", ".join(_flow(v) for v in value) + "]"
    if isinstance(value, dict):
        items = (f"{k if isinstance(k, str) else _flow(k)}: {_flow(v)}" for k, v in value.items())
        return "{" + ", ".join(items) + "}"
    return _scalar(value)


_SPECIAL_FLOATS = {"nan": ".nan", "inf": ".inf", "-inf": "-.inf"}


def _scalar(value: object) -> str:
    if value is None or isinstance(value, bool):
        return "null" if value is None else str(value).lower()
    if isinstance(value, float) and not math.isfinite(value):
        return _SPECIAL_FLOATS[str(value)]
    return repr(value) if isinstance(value, str | float) else str(value)


def format_issue(source: str, line: int, path: KeyPath | str, message: str) -> str:
    """One issue line, ``file:line: key.path: message``."""
    label = path if isinstance(path, str) else format_path(path)
    return f"{source}:{line}: {label}: {message}"


@dataclass(frozen=True)
class Document:
    """A parsed mission: ``data`` (dicts, tuples, scalars) and the line of every key path.

    For a mapping entry the recorded line is that of its key; for a list item, of the item.
    """

    source: str
    data: object
    lines: Mapping[KeyPath, int] = field(repr=False)

    def line_of(self, path: KeyPath) -> int:
        """The line of ``path``, or of its longest recorded prefix (a missing key's parent)."""
        for end in range(len(path), -1, -1):
            line = self.lines.get(tuple(path[:end]))
            if line is not None:
                return line
        return 1

    def issue(self, path: KeyPath, message: str) -> str:
        """An issue located at ``path``."""
        return format_issue(self.source, self.line_of(path), path, message)

    def by_line(self, issues: Iterable[str]) -> list[str]:
        """``issues`` of this document in line order (stable: same line keeps its order)."""
        start = len(self.source) + 1
        return sorted(issues, key=lambda issue: int(issue[start:].partition(":")[0]))


def read_source(path: str | os.PathLike[str]) -> str:
    """The text of a mission file; unreadable or non-UTF-8 files raise :class:`MissionError`."""
    source = os.fspath(path)
    try:
        raw = Path(path).read_bytes()
    except OSError as exc:
        reason = exc.strerror or str(exc)
        raise MissionError([format_issue(source, 0, "(file)", f"cannot read: {reason}")]) from None
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = raw.count(b"\n", 0, exc.start) + 1
        message = f"not UTF-8 text (byte 0x{raw[exc.start]:02x} at offset {exc.start})"
        raise MissionError([format_issue(source, line, "(file)", message)]) from None


def _syntax_issue(source: str, text: str, exc: yaml.YAMLError) -> str:
    if isinstance(exc, yaml.MarkedYAMLError):
        mark = exc.problem_mark or exc.context_mark
        line = mark.line + 1 if mark is not None else 1
        message = exc.problem or exc.context or "invalid YAML"
        if exc.problem and exc.context:
            where = f" on line {exc.context_mark.line + 1}" if exc.context_mark else ""
            message = f"{exc.problem.removeprefix('but ')} ({exc.context}{where})"
    elif isinstance(exc, yaml.reader.ReaderError):
        line = text.count("\n", 0, exc.position) + 1
        code = exc.character if isinstance(exc.character, int) else ord(exc.character)
        message = f"control character U+{code:04X} is not allowed"
    else:
        line, message = 1, str(exc)
    return format_issue(source, line, "(syntax)", f"YAML syntax error: {message}")


@dataclass
class _Converter:
    source: str
    constructor: yaml.SafeLoader
    lines: dict[KeyPath, int] = field(default_factory=dict)
    issues: list[str] = field(default_factory=list)
    count: int = 0
    active: set[int] = field(default_factory=set)

    def fail(self, node: Node, path: KeyPath, message: str) -> None:
        self.issues.append(format_issue(self.source, node.start_mark.line + 1, path, message))

    def convert(self, node: Node, path: KeyPath) -> object:
        self.count += 1
        if self.count > MAX_NODES:
            if self.count == MAX_NODES + 1:
                self.fail(node, path, f"document too large (more than {MAX_NODES} values)")
            return None
        if id(node) in self.active:
            self.fail(node, path, "recursive alias: a node cannot contain itself")
            return None
        if isinstance(node, ScalarNode):
            return self.scalar(node, path)
        self.active.add(id(node))
        try:
            if isinstance(node, SequenceNode) and node.tag == _SEQ_TAG:
                return self.sequence(node, path)
            if isinstance(node, MappingNode) and node.tag == _MAP_TAG:
                return self.mapping(node, path)
            self.fail(node, path, f"unsupported YAML tag {node.tag!r}")
            return None
        finally:
            self.active.discard(id(node))

    def scalar(self, node: ScalarNode, path: KeyPath) -> object:
        try:
            return self.constructor.construct_object(node, deep=True)
        except (yaml.YAMLError, ValueError) as exc:
            problem = getattr(exc, "problem", None) or str(exc)
            self.fail(node, path, f"cannot read value {node.value!r}: {problem}")
            return None

    def sequence(self, node: SequenceNode, path: KeyPath) -> tuple[object, ...]:
        items = []
        for i, child in enumerate(node.value):
            child_path = (*path, Index(i))
            self.lines[child_path] = child.start_mark.line + 1
            items.append(self.convert(child, child_path))
        return tuple(items)

    def mapping(self, node: MappingNode, path: KeyPath) -> dict[object, object]:
        result: dict[object, object] = {}
        for key_node, value_node in node.value:
            if key_node.tag == _MERGE_TAG:
                self.fail(key_node, path, "merge keys ('<<') are not supported; write keys out")
                continue
            if not isinstance(key_node, ScalarNode):
                self.fail(key_node, path, "a mapping key must be a plain scalar, not a list or map")
                continue
            key = self.scalar(key_node, path)
            key_path = (*path, key)
            line = key_node.start_mark.line + 1
            if key in result:
                first = self.lines[key_path]
                message = f"duplicate key {show(key)} (first given on line {first})"
                self.fail(key_node, key_path, message)
                continue
            self.lines[key_path] = line
            result[key] = self.convert(value_node, key_path)
        return result


def _prescan(text: str, source: str) -> None:
    """:func:`_scan` with libyaml, or PyYAML's own parser where libyaml finds a syntax error
    (so the message is PyYAML's, as for a file without the pre-scan)."""
    if _EventLoader is yaml.SafeLoader:
        _scan(text, source, _Loader)
        return
    try:
        _scan(text, source, _EventLoader)
    except yaml.YAMLError:
        _scan(text, source, _Loader)


def _scan(text: str, source: str, loader: type) -> None:
    """Bound the work of a document before it is composed: nesting depth, alias count and
    the number of values once aliases are expanded, all counted on the event stream.

    The expanded size is exact and costs one pass: each anchored node records its expanded
    size when it ends and an alias adds that size, so a 500-byte alias bomb is refused
    after a few hundred events instead of being expanded.
    """
    stack: list[list] = []  # per open collection: [anchor, expanded size]
    sizes: dict[str, int] = {}
    total = aliases = 0

    def refuse(event: yaml.Event, message: str) -> MissionError:
        line = event.start_mark.line + 1 if event.start_mark else 1
        return MissionError([format_issue(source, line, "(syntax)", message)])

    def add(n: int) -> int:
        if stack:
            stack[-1][1] += n
        return n

    for event in yaml.parse(text, Loader=loader):
        if isinstance(event, yaml.AliasEvent):
            aliases += 1
            if aliases > MAX_ALIASES:
                raise refuse(event, f"too many aliases (more than {MAX_ALIASES})")
            n = add(sizes.get(event.anchor, 1))
            total += n
        elif isinstance(event, yaml.ScalarEvent):
            total += add(1)
            if event.anchor is not None:
                sizes[event.anchor] = 1
        elif isinstance(event, yaml.CollectionStartEvent):
            if len(stack) >= MAX_DEPTH:
                raise refuse(event, f"nesting too deep (more than {MAX_DEPTH} levels)")
            total += 1
            stack.append([event.anchor, 1])
        elif isinstance(event, yaml.CollectionEndEvent):
            anchor, n = stack.pop()
            if anchor is not None:
                sizes[anchor] = n
            add(n)
        if total > MAX_NODES:
            raise refuse(
                event, f"document too large (more than {MAX_NODES} values with aliases expanded)"
            )


def parse_yaml(text: str, source: str = "<string>") -> Document:
    """Parse one YAML document into a :class:`Document`; any problem raises :class:`MissionError`.

    An empty document gives ``data = None`` (the schema then reports what is missing). The
    work is bounded before composing (:data:`MAX_DEPTH`, :data:`MAX_ALIASES`,
    :data:`MAX_NODES`); only PyYAML's safe constructor builds values.
    """
    try:
        _prescan(text, source)
        root = yaml.compose(text, Loader=_Loader)
        if root is None:
            return Document(source, None, {(): 1})
        converter = _Converter(source, _Loader(""))
        converter.lines[()] = root.start_mark.line + 1
        data = converter.convert(root, ())
    except yaml.YAMLError as exc:
        raise MissionError([_syntax_issue(source, text, exc)]) from None
    except RecursionError:
        raise MissionError([format_issue(source, 1, "(syntax)", "nesting too deep")]) from None
    if converter.issues:
        raise MissionError(converter.issues)
    return Document(source, data, dict(converter.lines))

"""A YAML loader for files a user (or an attacker) wrote: limited, strict, one-line errors.

:class:`LimitedLoader` is a ``yaml.SafeLoader`` (the C parser, ``CSafeLoader``,
where PyYAML was built with libyaml) with a composer that enforces, while it
builds the node graph and before anything is constructed:

* a nesting depth of at most :data:`MAX_DEPTH` levels (a 1000-deep ``[[[...]]]``
  otherwise ends in ``RecursionError``);
* at most :data:`MAX_NODES` nodes *after alias expansion*: an alias counts as
  the whole node it names, so a "billion laughs" alias bomb of a few hundred
  bytes is refused at once instead of being walked by every consumer; an alias
  to a node that contains it (``&a [*a]``) is refused too;
* no duplicate key in a mapping (PyYAML keeps the last one silently).

Errors are :class:`YamlError` with the key path where the problem sits (as far
as it is known) and a message that says where in the file, e.g.
``network.k: is a duplicate key (line 7, column 3)``.  Values the constructor
cannot build (a 5000-digit integer, the date 2001-13-45) are errors too, not a
``ValueError`` traceback.

:func:`load_file` is the one way a robot reads a YAML file a config names (the config
itself, the eBot's ``gains_file``): a bounded read of a regular file
(:func:`marabunta.files.read_small_file`) under these limits.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from typing import Any

import yaml
from yaml.composer import Composer
from yaml.events import AliasEvent
from yaml.nodes import MappingNode, Node, ScalarNode, SequenceNode

from marabunta import files
from marabunta.schema import join, join_user

MAX_DEPTH = 32
"""Deepest nesting accepted; a robot config needs 5 (``comms.settings.peers[0]``)."""

MAX_NODES = 100_000
"""Most nodes after alias expansion; 65,535 explicit ``swarm.ids`` fit."""

MAX_INT_CHARS = 100
"""Longest integer literal constructed (a 64-bit one in binary with ``_`` separators fits)."""

_MERGE_TAG = "tag:yaml.org,2002:merge"
_PARSER: type[Any] = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
# with libyaml: the Python composer (which the limits hook) over the C parser's events;
# without: SafeLoader, whose own composer is the Python one
_BASES: tuple[type[Any], ...] = (
    (Composer, _PARSER) if _PARSER is not yaml.SafeLoader else (_PARSER,)
)


class YamlError(Exception):
    """A document cannot be used; ``key`` is the key path ("" if unknown), ``message`` one line."""

    def __init__(self, key: str, message: str) -> None:
        self.key = key
        self.message = message
        super().__init__(f"{key}: {message}" if key else message)


def _where(mark: Any) -> str:
    return f"line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""


class _BadScalar(ValueError):
    """A scalar the loader refuses to construct; the message is shown as it is."""


class _Limited(yaml.YAMLError):
    """Raised inside the loader; :func:`load` turns it into :class:`YamlError`."""

    def __init__(self, key: str, problem: str, mark: Any) -> None:
        where = _where(mark)
        self.key = key
        self.message = f"{problem} ({where})" if where else problem
        super().__init__(self.message)


def _component(parent: Node | None, index: Any) -> str | int | None:
    """The key-path step from ``parent`` to the node composed at ``index``."""
    if isinstance(parent, SequenceNode):
        return int(index)
    if isinstance(parent, MappingNode) and isinstance(index, ScalarNode):
        return str(index.value)
    return None  # the root, or a mapping key being composed


def _walk(root: Node) -> Iterator[tuple[str, Node]]:
    """Every node once with its key path (keys are reported at the path they name)."""
    stack: list[tuple[str, Node]] = [("", root)]
    seen: set[int] = set()
    while stack:
        path, node = stack.pop()
        if id(node) in seen:
            continue
        seen.add(id(node))
        yield path, node
        if isinstance(node, SequenceNode):
            stack.extend((join(path, i), child) for i, child in enumerate(node.value))
        elif isinstance(node, MappingNode):
            for key, value in node.value:
                step = join_user(path, key.value) if isinstance(key, ScalarNode) else path
                stack.extend(((step, value), (step, key)))


def _find(root: Node | None, match: Callable[[Node], bool]) -> str:
    if root is None:
        return ""
    return next((path for path, node in _walk(root) if match(node)), "")


class LimitedLoader(*_BASES):  # type: ignore[misc]
    """Safe loader with depth, expansion and duplicate-key limits (see the module docstring)."""

    def __init__(self, stream: str) -> None:
        _PARSER.__init__(self, stream)
        Composer.__init__(self)
        self._path: list[str | int | None] = []
        self._nodes = 0
        self._deepest = 0
        self._measured: dict[str, tuple[int, int]] = {}  # anchor -> (expanded nodes, height)
        self._alias_used: str | None = None
        self._root: Node | None = None
        self.error_key: str | None = None  # where composing stood when the parser failed

    # -- limits while composing ---------------------------------------------------
    def _key(self) -> str:
        path = ""
        for step in self._path:
            if isinstance(step, int):
                path = join(path, step)
            elif step is not None:
                path = join_user(path, step)
        return path

    def _grow(self, n: int, mark: Any) -> None:
        self._nodes += n
        if self._nodes > MAX_NODES:
            via = f" through aliases such as *{self._alias_used}" if self._alias_used else ""
            raise _Limited(self._key(), f"expands to more than {MAX_NODES} YAML nodes{via}", mark)

    def _alias(self, event: AliasEvent) -> None:
        anchor = event.anchor
        if anchor in self.anchors and anchor not in self._measured:
            raise _Limited(
                self._key(), f"alias *{anchor} is inside the node it names", event.start_mark
            )
        # an undefined one: the composer says so
        size, height = self._measured.get(anchor, (0, 0)) if anchor is not None else (0, 0)
        reach = len(self._path) - 1 + height
        if reach > MAX_DEPTH:
            raise _Limited(
                self._key(),
                f"nests deeper than {MAX_DEPTH} levels through alias *{anchor}",
                event.start_mark,
            )
        self._alias_used = anchor
        self._deepest = max(self._deepest, reach)
        self._grow(size, event.start_mark)

    def compose_node(self, parent: Node | None, index: Any) -> Node:
        self._path.append(_component(parent, index))
        try:
            return self._compose_limited(parent, index)
        except yaml.YAMLError:
            if self.error_key is None:
                self.error_key = self._key()
            raise
        finally:
            self._path.pop()

    def _compose_limited(self, parent: Node | None, index: Any) -> Node:
        event = self.peek_event()
        if isinstance(event, AliasEvent):
            self._alias(event)
            return super().compose_node(parent, index)
        depth = len(self._path)
        if depth > MAX_DEPTH:
            raise _Limited(self._key(), f"nests deeper than {MAX_DEPTH} levels", event.start_mark)
        before, outer = self._nodes, self._deepest
        self._grow(1, event.start_mark)
        self._deepest = depth
        node: Node = super().compose_node(parent, index)
        if event.anchor is not None:
            self._measured[event.anchor] = (self._nodes - before, self._deepest - depth + 1)
        self._deepest = max(outer, self._deepest)
        return node

    def compose_mapping_node(self, anchor: str | None) -> MappingNode:
        node: MappingNode = super().compose_mapping_node(anchor)
        seen: set[Any] = set()
        for key_node, _value in node.value:
            if not isinstance(key_node, ScalarNode) or key_node.tag == _MERGE_TAG:
                continue
            key = self.construct_object(key_node)  # 1 and 0x1 are the same key, as in a dict
            if key in seen:
                raise _Limited(
                    join_user(self._key(), key_node.value),
                    "is a duplicate key (each key may appear once in a mapping)",
                    key_node.start_mark,
                )
            seen.add(key)
        return node

    def compose_document(self) -> Node:
        self._root = super().compose_document()
        return self._root

    # -- construction -------------------------------------------------------------
    def construct_object(self, node: Node, deep: bool = False) -> Any:
        try:
            return super().construct_object(node, deep)
        except yaml.YAMLError:
            raise
        except (ValueError, OverflowError, TypeError) as err:
            path = _find(self._root, lambda n: n is node) or self._key()
            problem = str(err) if isinstance(err, _BadScalar) else f"cannot be read: {err}"
            raise _Limited(path, problem, node.start_mark) from None

    def construct_bounded_int(self, node: ScalarNode) -> int:
        """An integer of at most :data:`MAX_INT_CHARS` characters (Python refuses to convert
        a decimal of more than 4300 digits; no option needs more than 64 bits)."""
        if len(node.value) > MAX_INT_CHARS:
            raise _BadScalar(
                f"is an integer written with {len(node.value)} characters; no option takes "
                "more than 64 bits"
            )
        return super().construct_yaml_int(node)


LimitedLoader.add_constructor("tag:yaml.org,2002:int", LimitedLoader.construct_bounded_int)


def _not_utf8(data: bytes, err: UnicodeDecodeError) -> YamlError:
    """Where the first bad byte is: its line, column and (if the rest parses) its key."""
    start = data.rfind(b"\n", 0, err.start) + 1
    line = data.count(b"\n", 0, err.start)
    column = len(data[start : err.start].decode("utf-8", "replace"))
    where = f"byte 0x{data[err.start]:02x} at line {line + 1}, column {column + 1}"
    key = ""
    loader = LimitedLoader(data.decode("utf-8", "replace"))
    try:
        root = loader.get_single_node()

        def covers(node: Node) -> bool:
            begin, end = node.start_mark, node.end_mark
            return isinstance(node, ScalarNode) and (
                (begin.line, begin.column) <= (line, column) < (end.line, end.column)
            )

        key = _find(root, covers)
    except yaml.YAMLError:
        pass
    finally:
        loader.dispose()
    return YamlError(key, f"is not UTF-8 text ({where})")


def load(data: bytes) -> Any:
    """Parse one YAML document from ``data`` under the limits; raise :class:`YamlError`."""
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        raise _not_utf8(data, err) from None
    loader = LimitedLoader(text)
    try:
        return loader.get_single_data()
    except _Limited as err:
        raise YamlError(err.key, err.message) from None
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        problem = getattr(err, "problem", None) or str(err).splitlines()[0] or "invalid YAML"
        if problem == "exceeded maximum nesting depth":  # libyaml's own limit (1000 levels)
            problem = f"nests deeper than {MAX_DEPTH} levels"
        where = _where(mark)
        key = loader.error_key or ""
        raise YamlError(key, f"{problem} ({where})" if where else problem) from None
    finally:
        loader.dispose()


def load_file(path: str | os.PathLike[str], limit: int) -> Any:
    """Parse the YAML file ``path`` of at most ``limit`` bytes under the limits.

    Raises :class:`marabunta.files.FileProblem` (:class:`~marabunta.files.FileMissing`
    if there is no such file) when the file cannot be read, :class:`YamlError` when its
    text is not a YAML document within the limits: nothing else, and never blocks.
    """
    return load(files.read_small_file(path, limit).data)


__all__ = ["MAX_DEPTH", "MAX_NODES", "LimitedLoader", "YamlError", "load", "load_file"]

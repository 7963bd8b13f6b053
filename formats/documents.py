"""JSON and TOML documents as every reader of the toolkit parses them: nested at most
`MAX_DEPTH` arrays and objects (tables) deep, and checked against a shape where a reader
uses their keys.

The standard parsers recurse, so a document nested 100,000 deep raises RecursionError (or,
just under the interpreter's limit, parses into data that every later `json.dumps` or
comparison recurses into); here both are one FormatError naming the file. Shapes say what
each key a command reads must hold (`NUMBER`, `str`, `[item]`, `{key: shape}`), so a value
of another type is refused when the file is read, not where a command later trips on it.
"""

from __future__ import annotations

import json
import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from formats.errors import FormatError

MAX_DEPTH = 64
"""Arrays and objects (TOML: tables and arrays) nested deeper than this are refused: the
toolkit's own files nest at most 6 deep."""


class Number:
    """The shape of a JSON number: an int or a float, not a bool, finite."""

    def __repr__(self) -> str:
        return "NUMBER"


NUMBER = Number()
"""A finite number (booleans are not numbers here, as `true` is not `1` in JSON)."""


@dataclass(frozen=True)
class Maybe:
    """An object key that may be absent (a newer minor's, or optional)."""

    shape: Shape


@dataclass(frozen=True)
class OrNull:
    """A value that may be null."""

    shape: Shape


@dataclass(frozen=True)
class Each:
    """An object of any keys, each value of `shape`."""

    shape: Shape


Shape = Any
"""NUMBER, a type (str, bool, int: a whole number, list, dict), [item shape], {key: shape}
(every key present unless `Maybe`; keys the shape does not list are free), `OrNull` or
`Each`."""


_CONTAINERS = (dict, list)


def _too_deep(value: Any) -> bool:
    """Whether `value` nests more than MAX_DEPTH containers deep, level by level (no
    recursion; the parsers give plain dicts and lists, so exact types suffice)."""
    level = [value] if type(value) in _CONTAINERS else []
    depth = 0
    while level:
        depth += 1
        if depth > MAX_DEPTH:
            return True
        below: list[Any] = []
        for container in level:
            items = container.values() if type(container) is dict else container
            below.extend([v for v in items if type(v) in _CONTAINERS])
        level = below
    return False


def _deep(origin: str) -> FormatError:
    return FormatError(f"{origin}: nested deeper than {MAX_DEPTH} arrays or objects")


def load_json(data: str | bytes, origin: str) -> Any:
    """Parse a JSON document; FormatError (naming `origin`) if it is not JSON or nests
    deeper than MAX_DEPTH. NaN and Infinity parse as Python writes them: shapes (`NUMBER`)
    refuse them where a reader needs a number."""
    try:
        value = json.loads(data)
    except RecursionError:
        raise _deep(origin) from None
    except ValueError as exc:  # UnicodeDecodeError too
        raise FormatError(f"{origin}: not JSON ({exc})") from None
    if _too_deep(value):
        raise _deep(origin)
    return value


def load_toml(text: str, origin: str) -> dict[str, Any]:
    """Parse a TOML document; FormatError (naming `origin`) if it is not TOML or nests
    deeper than MAX_DEPTH."""
    from formats import toml  # here: the vehicle's `from curves import Bundle` reads no TOML

    try:
        value = toml.loads(text)
    except RecursionError:
        raise _deep(origin) from None
    except toml.TOMLDecodeError as exc:
        raise FormatError(f"{origin}: not valid TOML ({exc})") from None
    if _too_deep(value):
        raise _deep(origin)
    return value


_TYPE_NAMES: Mapping[type, str] = {
    list: "an array",
    dict: "an object",
    str: "a string",
    bool: "true or false",
    int: "a whole number",
}


def describe(shape: Shape) -> str:
    """A shape in words, for the one-line error."""
    if shape is NUMBER:
        return "a finite number"
    if isinstance(shape, OrNull):
        return f"{describe(shape.shape)} or null"
    if isinstance(shape, list):
        return f"an array of {describe(shape[0]).split(' ', 1)[1]}s"
    if isinstance(shape, dict | Each):
        return "an object"
    return _TYPE_NAMES[shape]


def matches(value: Any, shape: Shape) -> bool:
    """Whether `value` itself is of `shape` (its items not looked into)."""
    if shape is NUMBER:
        return (
            isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
        )
    if isinstance(shape, OrNull):
        return value is None or matches(value, shape.shape)
    if isinstance(shape, list):
        return isinstance(value, list)
    if isinstance(shape, dict | Each):
        return isinstance(value, dict)
    if shape is int:
        return isinstance(value, int) and not isinstance(value, bool)
    return isinstance(value, shape)


def check_shape(value: Any, shape: Shape, where: str) -> None:
    """FormatError naming the first part of `value` (by its path under `where`) that is not
    of `shape`, or a key the shape needs that is missing. Iterative: documents are
    MAX_DEPTH deep at most anyway."""
    pending = deque([(value, shape, where)])
    while pending:
        item, want, path = pending.popleft()
        if not matches(item, want):
            raise FormatError(f"{path} is not {describe(want)}")
        if isinstance(want, OrNull):
            if item is not None:
                pending.append((item, want.shape, path))
        elif isinstance(want, list):
            pending += [(v, want[0], f"{path}[{i}]") for i, v in enumerate(item)]
        elif isinstance(want, Each):
            pending += [(v, want.shape, f"{path}.{k}") for k, v in item.items()]
        elif isinstance(want, dict):
            for key, sub in want.items():
                if isinstance(sub, Maybe):
                    if key in item:
                        pending.append((item[key], sub.shape, f"{path}.{key}"))
                elif key not in item:
                    raise FormatError(f"{path} has no {key}")
                else:
                    pending.append((item[key], sub, f"{path}.{key}"))

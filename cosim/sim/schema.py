"""TOML tables -> frozen dataclasses, typed by the dataclasses' own hints.

One mechanism for scenario files, sweep specs and campaign specs:

* a field's type hint fixes what its TOML value may be: ``bool``, ``int``, ``float`` (finite;
  an integer is accepted), ``str``, ``Path`` (relative to the file's directory), an ``Enum``
  (by value), ``tuple[X, ...]`` and ``tuple[X, Y]`` (arrays), ``X | None`` (TOML has no null:
  a value given is an X), ``Mapping[str, X]`` (a table of X, read into a dict in file order),
  a nested dataclass (a table) and ``Any`` (taken as it is);
* a key the dataclass does not have is an error with the nearest valid key suggested, a field
  without a default is required, and ``aliases`` maps extra names onto fields;
* ``field(metadata=parse(fn))`` hands a field's raw value to ``fn(value, key, base)`` for
  shapes the hints do not say (e.g. "a string or a list of them");
* checks across fields live in the dataclass's ``__post_init__``: a ``ConfigError`` raised
  there with the field name as ``key`` is reported under the table's full key.

Every problem is one ``ConfigError`` that carries the file and the dotted key as data;
``str()`` is the one line "FILE: KEY: message".
"""

from __future__ import annotations

import collections.abc
import dataclasses
import difflib
import enum
import math
import re
import sys
import types
import typing
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any, TypeVar

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on 3.10 only
    import tomli as tomllib

T = TypeVar("T")
E = TypeVar("E", bound="ConfigError")
Parser = Callable[[Any, str, Path], Any]  # (raw value, dotted key, base directory) -> value

_PARSE = "cosim.schema.parse"
_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")


class ConfigError(ValueError):
    """An invalid input file or value. ``file`` and ``key`` are data (either may be None);
    ``str()`` is "FILE: KEY: message" on one line."""

    def __init__(self, message: str, *, file: str | Path | None = None,
                 key: str | None = None) -> None:
        self.message = _one_line(" ".join(str(message).split()))  # guarantee a single line
        self.file = _one_line(str(file)) if file is not None else None
        self.key = _one_line(key) if key is not None else None
        super().__init__(": ".join(p for p in (self.file, self.key, self.message) if p))

    def __reduce__(self) -> tuple[Any, ...]:
        # keyword-only data would be lost by the default (args-only) pickling
        return _rebuild, (type(self), self.message, self.file, self.key)

    def located(self, file: str | Path | None, error: type[E] | None = None,
                key_prefix: str = "") -> E:
        """This problem as an ``error`` (default: the same type) naming ``file``, with
        ``key_prefix`` before the key."""
        cls: type[Any] = error if error is not None else type(self)
        key = join_key(key_prefix, self.key) if key_prefix else self.key
        return typing.cast(E, cls(self.message, file=file, key=key))


def _one_line(text: str) -> str:
    """``text`` with control characters (newline, NUL, ...) escaped: one printable line."""
    if text.isprintable():
        return text
    return "".join(c if c.isprintable() else c.encode("unicode_escape").decode("ascii")
                   for c in text)


def _rebuild(cls: type[ConfigError], message: str, file: str | None,
             key: str | None) -> ConfigError:
    return cls(message, file=file, key=key)


def join_key(prefix: str, key: str | None) -> str:
    """The dotted key ``prefix.key`` (``prefix[i]...`` for an array index)."""
    if not key:
        return prefix
    if not prefix:
        return key
    return f"{prefix}{key}" if key.startswith("[") else f"{prefix}.{key}"


def quote_key(name: str) -> str:
    """A table key as TOML spells it: bare if it can be, else a quoted string."""
    if _BARE_KEY.fullmatch(name):
        return name
    return '"' + name.replace("\\", "\\\\").replace('"', '\\"') + '"'


def parse(fn: Parser) -> dict[str, Parser]:
    """``dataclasses.field`` metadata: convert this field's raw TOML value with ``fn``."""
    return {_PARSE: fn}


def require(ok: bool, key: str, message: str) -> None:
    if not ok:
        raise ConfigError(message, key=key)


def read_toml(path: Path, what: str, error: type[ConfigError]) -> dict[str, Any]:
    """A TOML file as a dict; an unreadable or malformed file raises ``error`` with one line
    naming the file."""
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise error(f"cannot read {what} ({exc.strerror})", file=path) from exc
    except UnicodeDecodeError as exc:  # Latin-1 or binary: TOML files are UTF-8
        raise error(f"not a UTF-8 text file (byte {exc.start}: {exc.reason})",
                    file=path) from exc
    except ValueError as exc:  # e.g. a NUL byte in the path
        raise error(f"cannot read {what} ({exc})", file=path) from exc
    if text.startswith("\ufeff"):  # a byte-order mark (Windows editors): TOML has none
        text = text[1:]
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise error(f"malformed TOML: {exc}", file=path) from exc


# Names that become file or directory names (runs/<name>, samples/<variant>__NNNN.toml) or
# SUMO ids: a portable file-name character set, no leading "." (no "..", no hidden files),
# bounded so that the names derived from them stay far below the 255-byte file-name limit.
NAME_MAX_CHARS = 80
_SAFE_NAME = re.compile(r"[A-Za-z0-9_+-][A-Za-z0-9_.+-]*")


def check_name(value: str, key: str, allow_dot: bool = True) -> None:
    """A ``ConfigError`` at ``key`` unless ``value`` is a safe name: letters, digits,
    ``_ - + .`` (``.`` only if ``allow_dot``), not starting with ``.``, 1 to
    ``NAME_MAX_CHARS`` characters."""
    allowed = "letters, digits, '_', '-', '+'" + (", '.'" if allow_dot else "")
    if not value:
        raise ConfigError(f"must not be empty (a name made of {allowed})", key=key)
    if len(value) > NAME_MAX_CHARS:
        raise ConfigError(f"is {len(value)} characters long, at most {NAME_MAX_CHARS}",
                          key=key)
    if not _SAFE_NAME.fullmatch(value) or (not allow_dot and "." in value):
        lead = ", not starting with '.'" if allow_dot else ""
        raise ConfigError(f"{value!r}: use only {allowed}{lead} (it names files or SUMO ids)",
                          key=key)


def check_range(value: float, key: str, low: float, high: float) -> None:
    """A ``ConfigError`` at ``key`` unless ``low <= value <= high``."""
    if not low <= value <= high:
        def text(v: float) -> str:
            return str(v) if isinstance(v, int) else f"{v:g}"

        raise ConfigError(f"must be in [{text(low)}, {text(high)}], got {value!r}", key=key)


def suggest(name: str, candidates: Iterable[str]) -> str:
    """" (did you mean 'x'?)" for the nearest candidate, or ""."""
    close = difflib.get_close_matches(name, list(candidates), n=1, cutoff=0.6)
    return f" (did you mean {close[0]!r}?)" if close else ""


def build(cls: type[T], table: Mapping[str, Any], where: str = "", base: Path | None = None,
          aliases: Mapping[str, str] | None = None, list_keys: bool = False) -> T:
    """``cls`` from one TOML table; ``where`` is the table's dotted key ("" at top level),
    ``base`` the directory relative paths start from, ``list_keys`` names every valid key
    after an unknown one."""
    base = base if base is not None else Path.cwd()
    aliases = aliases or {}
    if not isinstance(table, Mapping):
        raise ConfigError(f"expected a table, got {table!r}", key=where or None)
    hints = typing.get_type_hints(cls)
    by_name = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    values: dict[str, Any] = {}
    for key, value in table.items():
        name = aliases.get(key, key)
        here = join_key(where, quote_key(key))
        if name not in by_name:
            hint = suggest(key, [*by_name, *aliases])
            listed = f"; expected {', '.join(by_name)}" if list_keys else ""
            raise ConfigError(f"unknown key{hint}{listed}", key=here)
        if name in values:
            raise ConfigError(f"given twice (also as {name!r})", key=here)
        parser = by_name[name].metadata.get(_PARSE)
        values[name] = (parser(value, here, base) if parser is not None
                        else convert(hints[name], value, here, base))
    for f in by_name.values():
        if (f.name not in values and f.default is dataclasses.MISSING
                and f.default_factory is dataclasses.MISSING):
            raise ConfigError("missing required key", key=join_key(where, f.name))
    try:
        return cls(**values)
    except ConfigError as exc:  # a check in __post_init__, keyed by the field name
        raise exc.located(exc.file, key_prefix=where) if where else exc from None


def convert(hint: Any, value: Any, where: str, base: Path) -> Any:
    """Check and convert one TOML value to the declared type; ``where`` is its dotted key."""
    origin = typing.get_origin(hint)
    if hint is Any:
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"expected true or false, got {value!r}", key=where)
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"expected an integer, got {value!r}", key=where)
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"expected a number, got {value!r}", key=where)
        if not math.isfinite(value):
            raise ConfigError(f"expected a finite number, got {value!r}", key=where)
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"expected a string, got {value!r}", key=where)
        return value
    if hint is Path:
        if not isinstance(value, str) or not value:
            raise ConfigError(f"expected a file path string, got {value!r}", key=where)
        path = Path(value).expanduser()
        return path if path.is_absolute() else (base / path).resolve()
    if isinstance(hint, type) and issubclass(hint, enum.Enum):
        try:
            return hint(value)
        except ValueError:
            options = [m.value for m in hint]
            raise ConfigError(f"expected one of {options}, got {value!r}", key=where) from None
    if origin is tuple:
        args = typing.get_args(hint)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"expected an array, got {value!r}", key=where)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(convert(args[0], item, f"{where}[{i}]", base)
                         for i, item in enumerate(value))
        if len(args) != len(value):
            raise ConfigError(f"expected {len(args)} values, got {len(value)}", key=where)
        return tuple(convert(arg, item, f"{where}[{i}]", base)
                     for i, (arg, item) in enumerate(zip(args, value)))
    if origin in (collections.abc.Mapping, dict):
        key_hint, value_hint = typing.get_args(hint)
        if key_hint is not str:  # pragma: no cover - a schema bug, not an input error
            raise TypeError(f"{where}: table keys are strings, not {key_hint!r}")
        if not isinstance(value, Mapping):
            raise ConfigError(f"expected a table, got {value!r}", key=where)
        return {k: convert(value_hint, v, join_key(where, quote_key(k)), base)
                for k, v in value.items()}
    if origin in (typing.Union, types.UnionType) and type(None) in typing.get_args(hint):
        # optional field: TOML has no null, so a value given is of the other type
        (other,) = [a for a in typing.get_args(hint) if a is not type(None)]
        return convert(other, value, where, base)
    if dataclasses.is_dataclass(hint):
        if not isinstance(value, Mapping):
            first = dataclasses.fields(hint)[0].name
            raise ConfigError(f"expected a table like {{{first} = ..., ...}}, got {value!r}",
                              key=where)
        return build(typing.cast(type, hint), value, where, base)
    raise TypeError(f"{where}: unsupported field type {hint!r}")  # pragma: no cover

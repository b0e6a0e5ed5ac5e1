"""Validation of nested mappings (parsed TOML or JSON) with errors that name key and source."""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from typing import Any


def _finite(value: int | float) -> bool:
    try:
        return math.isfinite(value)
    except OverflowError:  # an integer beyond float range
        return False


class ConfigError(ValueError):
    """A configuration value is missing, unknown, mistyped or non-physical.

    Attributes:
        source: the file (or other origin) the value came from.
        key: the dotted key, e.g. ``mass.m_x``.
    """

    def __init__(self, source: str, key: str, message: str) -> None:
        self.source = source
        self.key = key
        self.message = message
        super().__init__(f"{source}: {key}: {message}")

    def __reduce__(self) -> tuple[type, tuple[str, str, str]]:
        # Pickled with its three arguments: a ConfigError raised in a campaign's worker process reaches
        # the parent as itself (the default would call __init__ with the one formatted string and fail).
        return (type(self), (self.source, self.key, self.message))


class Section:
    """A view of one table of a configuration that records which keys were read.

    Call :meth:`done` after reading to reject unknown (e.g. misspelt) keys.
    """

    def __init__(self, data: Any, source: str, prefix: str = "") -> None:
        if not isinstance(data, Mapping):
            raise ConfigError(source, prefix or "<root>", f"expected a table, got {type(data).__name__}")
        self._data = data
        self.source = source
        self.prefix = prefix
        self._seen: set[str] = set()

    def _key(self, name: str) -> str:
        return f"{self.prefix}.{name}" if self.prefix else name

    def error(self, name: str, message: str) -> ConfigError:
        return ConfigError(self.source, self._key(name), message)

    def has(self, name: str) -> bool:
        return name in self._data

    def keys(self) -> list[str]:
        """The table's keys as written (for tables whose keys are data, e.g. ESC indices)."""
        return [str(k) for k in self._data]

    def raw(self, name: str, default: Any = ...) -> Any:
        self._seen.add(name)
        if name not in self._data:
            if default is ...:
                raise self.error(name, "missing required key")
            return default
        return self._data[name]

    def section(self, name: str, optional: bool = False) -> Section:
        if optional and name not in self._data:
            self._seen.add(name)
            return Section({}, self.source, self._key(name))
        return Section(self.raw(name), self.source, self._key(name))

    def number(
        self,
        name: str,
        default: Any = ...,
        *,
        positive: bool = False,
        nonnegative: bool = False,
        nonpositive: bool = False,
        minimum: float | None = None,
        maximum: float | None = None,
    ) -> float:
        value = self.raw(name, default)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.error(name, f"expected a number, got {value!r}")
        try:
            value = float(value)
        except OverflowError:  # an integer beyond float range (TOML allows 10**400)
            raise self.error(name, f"must be finite, got {value!r}") from None
        if not math.isfinite(value):
            raise self.error(name, f"must be finite, got {value!r}")
        if positive and value <= 0:
            raise self.error(name, f"must be > 0, got {value!r}")
        if nonnegative and value < 0:
            raise self.error(name, f"must be >= 0, got {value!r}")
        if nonpositive and value > 0:
            raise self.error(name, f"must be <= 0, got {value!r}")
        if minimum is not None and value < minimum:
            raise self.error(name, f"must be >= {minimum}, got {value!r}")
        if maximum is not None and value > maximum:
            raise self.error(name, f"must be <= {maximum}, got {value!r}")
        return value

    def integer(self, name: str, default: Any = ..., *, minimum: int | None = None,
                maximum: int | None = None) -> int:
        value = self.raw(name, default)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(name, f"expected an integer, got {value!r}")
        if minimum is not None and value < minimum:
            raise self.error(name, f"must be >= {minimum}, got {value!r}")
        if maximum is not None and value > maximum:
            raise self.error(name, f"must be <= {maximum}, got {value!r}")
        return value

    def string(self, name: str, default: Any = ..., *, choices: Iterable[str] | None = None) -> str:
        value = self.raw(name, default)
        if not isinstance(value, str):
            raise self.error(name, f"expected a string, got {value!r}")
        if choices is not None:
            options = list(choices)
            if value not in options:
                raise self.error(name, f"unknown value {value!r}; expected one of {', '.join(options)}")
        return value

    def boolean(self, name: str, default: Any = ...) -> bool:
        value = self.raw(name, default)
        if not isinstance(value, bool):
            raise self.error(name, f"expected true or false, got {value!r}")
        return value

    def vector(self, name: str, length: int, default: Any = ..., *, nonnegative: bool = False,
               positive: bool = False) -> tuple[float, ...]:
        value = self.raw(name, default)
        if not isinstance(value, (list, tuple)) or len(value) != length:
            raise self.error(name, f"expected a list of {length} numbers, got {value!r}")
        out = []
        for i, item in enumerate(value):
            if isinstance(item, bool) or not isinstance(item, (int, float)) or not _finite(item):
                raise self.error(name, f"element {i} must be a finite number, got {item!r}")
            if nonnegative and item < 0:
                raise self.error(name, f"element {i} must be >= 0, got {item!r}")
            if positive and item <= 0:
                raise self.error(name, f"element {i} must be > 0, got {item!r}")
            out.append(float(item))
        return tuple(out)

    def done(self) -> None:
        """Raise on keys that were never read (unknown or misspelt)."""
        extra = sorted(set(self._data) - self._seen)
        if extra:
            raise self.error(extra[0], f"unknown key (known here: {', '.join(sorted(self._seen)) or 'none'})")

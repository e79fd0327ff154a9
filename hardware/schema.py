"""Strict reading of TOML tables: every key checked, unknown keys refused.

Each helper raises :class:`~hardware.errors.ConfigError` naming the file, the
dotted key, the value and what is allowed.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from hardware.errors import ConfigError


def load_toml(path: str | Path) -> dict[str, Any]:
    """Read a TOML file.

    Args:
        path: File to read.

    Returns:
        The parsed table.

    Raises:
        ConfigError: If the file is missing or not valid TOML.
    """
    p = Path(path)
    try:
        with p.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(str(p), "<file>", str(p), "an existing TOML file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(str(p), "<file>", str(exc), "valid TOML") from None


class Table:
    """A view of one TOML table that tracks which keys were read.

    Args:
        data: The raw table.
        source: File name, for error messages.
        prefix: Dotted path of this table inside the file.
    """

    def __init__(self, data: Mapping[str, Any], source: str, prefix: str = "") -> None:
        if not isinstance(data, Mapping):
            raise ConfigError(source, prefix or "<root>", data, "a table")
        self.data = data
        self.source = source
        self.prefix = prefix
        self._seen: set[str] = set()

    def key(self, name: str) -> str:
        """Return the dotted name of ``name`` inside this table."""
        return f"{self.prefix}.{name}" if self.prefix else name

    def error(self, name: str, value: object, allowed: str) -> ConfigError:
        """Build a ConfigError for ``name``."""
        return ConfigError(self.source, self.key(name), value, allowed)

    def has(self, name: str) -> bool:
        """Whether ``name`` is present."""
        return name in self.data

    def _get(self, name: str, default: Any) -> Any:
        self._seen.add(name)
        if name in self.data:
            return self.data[name]
        if default is _REQUIRED:
            raise self.error(name, "<missing>", "a value (the key is required)")
        return default

    def number(
        self,
        name: str,
        default: Any = None,
        *,
        lo: float = -math.inf,
        hi: float = math.inf,
        lo_open: bool = False,
        integer: bool = False,
    ) -> Any:
        """Read a number in ``[lo, hi]`` (or ``(lo, hi]`` with ``lo_open``)."""
        v = self._get(name, _REQUIRED if default is None else default)
        kind = "an integer" if integer else "a number"
        ok_type = isinstance(v, int) if integer else isinstance(v, (int, float))
        if isinstance(v, bool) or not ok_type or not math.isfinite(float(v)):
            raise self.error(name, v, f"{kind} in {_range(lo, hi, lo_open)}")
        if (v <= lo if lo_open else v < lo) or v > hi:
            raise self.error(name, v, f"{kind} in {_range(lo, hi, lo_open)}")
        return int(v) if integer else float(v)

    def integer(self, name: str, default: Any = None, *, lo: float = -math.inf,
                hi: float = math.inf) -> int:
        """Read an integer in ``[lo, hi]``."""
        return int(self.number(name, default, lo=lo, hi=hi, integer=True))

    def boolean(self, name: str, default: Any = None) -> bool:
        """Read a boolean."""
        v = self._get(name, _REQUIRED if default is None else default)
        if not isinstance(v, bool):
            raise self.error(name, v, "true or false")
        return v

    def string(self, name: str, default: Any = None, *,
               choices: Iterable[str] | None = None) -> str:
        """Read a string, optionally one of ``choices``."""
        v = self._get(name, _REQUIRED if default is None else default)
        opts = list(choices) if choices is not None else None
        if not isinstance(v, str) or (opts is not None and v not in opts):
            raise self.error(name, v, " | ".join(opts) if opts else "a string")
        return v

    def vector(self, name: str, length: int, default: Any = None) -> tuple[float, ...]:
        """Read a list of ``length`` finite numbers."""
        v = self._get(name, _REQUIRED if default is None else default)
        if (
            not isinstance(v, (list, tuple))
            or len(v) != length
            or not all(
                isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
                for x in v
            )
        ):
            raise self.error(name, v, f"a list of {length} finite numbers")
        return tuple(float(x) for x in v)

    def sub(self, name: str, required: bool = False) -> Table:
        """Read a sub-table (empty if absent and not required)."""
        v = self._get(name, _REQUIRED if required else {})
        return Table(v, self.source, self.key(name))

    def tables(self, name: str) -> list[Table]:
        """Read an array of tables (``[[name]]``)."""
        v = self._get(name, _REQUIRED)
        if not isinstance(v, list) or not all(isinstance(x, Mapping) for x in v):
            raise self.error(name, v, "an array of tables ([[...]])")
        return [Table(x, self.source, f"{self.key(name)}[{i}]") for i, x in enumerate(v)]

    def finish(self) -> None:
        """Refuse any key that was not read.

        Raises:
            ConfigError: Naming the first unknown key and the known ones.
        """
        unknown = sorted(set(self.data) - self._seen)
        if unknown:
            known = ", ".join(sorted(self._seen)) or "none"
            raise self.error(unknown[0], self.data[unknown[0]], f"known keys here: {known}")


class _Required:
    def __repr__(self) -> str:
        return "<required>"


_REQUIRED: Any = _Required()


def _range(lo: float, hi: float, lo_open: bool) -> str:
    left = "(" if lo_open else "["
    return f"{left}{lo:g}, {hi:g}]"

"""TOML configuration: loading, merging and checked access.

A bad config gives one line that names the file, the key and the problem, as a :class:`ConfigError`.
"""

from __future__ import annotations

import argparse
import math
import tomllib
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"

_MISSING = object()


class ConfigError(ValueError):
    """A configuration value is missing, of the wrong type or out of range."""


def parse_address(text: str) -> tuple[str, int]:
    """``HOST:PORT`` (or ``:PORT`` for 127.0.0.1) from the command line."""
    host, _, port = text.rpartition(":")
    try:
        return (host or "127.0.0.1", int(port))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}") from None


def load_toml(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    try:
        with path.open("rb") as f:
            data = tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such config file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    return data


def resolve(name: str | Path, subdir: str = "") -> Path:
    """A config named by path, or by bare name under configs/<subdir>/NAME.toml."""
    p = Path(name)
    if p.suffix == ".toml" or p.exists():
        return p
    return CONFIG_DIR / subdir / f"{name}.toml"


def merge(base: dict[str, Any], override: dict[str, Any]) -> dict[str, Any]:
    """Deep merge of two tables: keys in ``override`` win; nested tables merge."""
    out = dict(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merge(out[key], value)
        else:
            out[key] = value
    return out


class Section:
    """Checked read access to one TOML table; remembers where it came from for error messages."""

    def __init__(self, table: dict[str, Any] | None, source: str, path: tuple[str, ...] = ()):
        self.table = table if table is not None else {}
        self.source = source
        self.path = path
        self.where = f"{source} [{'.'.join(path)}]" if path else source
        if not isinstance(self.table, dict):
            raise ConfigError(f"{self.where}: must be a table")

    def _fail(self, key: str, problem: str) -> ConfigError:
        return ConfigError(f"{self.where} {key}: {problem}")

    @contextmanager
    def refusals(self, key: str) -> Iterator[None]:
        """Turn a module constructor's ValueError (e.g. gains that do not stabilize) into a ConfigError that
        names ``key``; a ConfigError passes through unchanged."""
        try:
            yield
        except ConfigError:
            raise
        except ValueError as exc:
            raise self._fail(key, str(exc)) from None

    def sub(self, key: str) -> Section:
        value = self.table.get(key, {})
        if not isinstance(value, dict):
            raise self._fail(key, "must be a table")
        return Section(value, self.source, (*self.path, key))

    def number(
        self,
        key: str,
        default: Any = _MISSING,
        *,
        lo: float | None = None,
        hi: float | None = None,
        lo_open: bool = False,
    ) -> float:
        if key not in self.table:
            if default is _MISSING:
                raise self._fail(key, "missing")
            return default
        value = self.table[key]
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise self._fail(key, f"must be a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise self._fail(key, f"must be finite, got {value!r}")
        if lo is not None and (value < lo or (lo_open and value == lo)):
            raise self._fail(key, f"must be {'>' if lo_open else '>='} {lo:g}, got {value:g}")
        if hi is not None and value > hi:
            raise self._fail(key, f"must be <= {hi:g}, got {value:g}")
        return value

    def integer(self, key: str, default: Any = _MISSING, *, lo: int | None = None, hi: int | None = None) -> int:
        if key not in self.table:
            if default is _MISSING:
                raise self._fail(key, "missing")
            return default
        value = self.table[key]
        if isinstance(value, bool) or not isinstance(value, int):
            raise self._fail(key, f"must be an integer, got {value!r}")
        if lo is not None and value < lo:
            raise self._fail(key, f"must be >= {lo}, got {value}")
        if hi is not None and value > hi:
            raise self._fail(key, f"must be <= {hi}, got {value}")
        return value

    def string(self, key: str, default: Any = _MISSING, *, choices: tuple[str, ...] | None = None) -> str:
        if key not in self.table:
            if default is _MISSING:
                raise self._fail(key, "missing")
            return default
        value = self.table[key]
        if not isinstance(value, str):
            raise self._fail(key, f"must be a string, got {value!r}")
        if choices is not None and value not in choices:
            raise self._fail(key, f"must be one of {', '.join(choices)}; got {value!r}")
        return value

    def boolean(self, key: str, default: Any = _MISSING) -> bool:
        if key not in self.table:
            if default is _MISSING:
                raise self._fail(key, "missing")
            return default
        value = self.table[key]
        if not isinstance(value, bool):
            raise self._fail(key, f"must be true or false, got {value!r}")
        return value

    def vector(self, key: str, length: int, default: Any = _MISSING, *, lo: float | None = None) -> list[float]:
        if key not in self.table:
            if default is _MISSING:
                raise self._fail(key, "missing")
            return list(default)
        value = self.table[key]
        if isinstance(value, int | float) and not isinstance(value, bool):
            value = [value] * length
        if not isinstance(value, list) or len(value) != length:
            raise self._fail(key, f"must be a number or a list of {length} numbers, got {value!r}")
        out = []
        for v in value:
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise self._fail(key, f"entries must be finite numbers, got {v!r}")
            if lo is not None and v < lo:
                raise self._fail(key, f"entries must be >= {lo:g}, got {v:g}")
            out.append(float(v))
        return out

    def check_known(self, keys: set[str] | Callable[[str], bool]) -> None:
        """Refuse keys this section does not know (catches typos such as ``dleta``)."""
        for key in self.table:
            ok = keys(key) if callable(keys) else key in keys
            if not ok:
                raise self._fail(key, "unknown key")

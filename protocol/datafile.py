"""Typed, located reading of the project's data files (TOML or JSON tables).

Every data file of the project (vehicle description, controller configuration,
mission) is a table of tables whose errors must name the file, the dotted key and the
reason (:class:`protocol.errors.KeyedValueError`). :class:`TableReader` is that access
once; each file kind passes its own error class. Written here because the stdlib's
``tomllib`` parses but does not validate, and a schema library (pydantic, jsonschema)
would be a runtime dependency for six typed getters.
"""

from __future__ import annotations

import json
import math
import tomllib
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from protocol.errors import KeyedValueError

__all__ = ["ErrorFactory", "TableReader", "frozen_array", "read_table_file"]

FloatArray = NDArray[np.float64]

#: Builds the error of one file kind: ``(key, reason, path) -> KeyedValueError``.
ErrorFactory = Callable[[str, str, "str | None"], KeyedValueError]

_MISSING: Any = object()


def frozen_array(values: Sequence[float] | FloatArray) -> FloatArray:
    """A float64 copy that cannot be written to (data-file values are read-only)."""
    a = np.array(values, dtype=np.float64)
    a.setflags(write=False)
    return a


def read_table_file(path: Path, make_error: ErrorFactory) -> dict[str, Any]:
    """Parse a ``.toml`` or ``.json`` file into its top-level table; errors say where."""
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as err:
        raise make_error("<file>", f"cannot read: {err.strerror}", str(path)) from err
    except UnicodeDecodeError as err:
        why = f"not UTF-8 text (byte {err.start}): not a TOML or JSON file"
        raise make_error("<file>", why, str(path)) from err
    if path.suffix.lower() == ".json":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as err:
            raise make_error("<json>", f"line {err.lineno} column {err.colno}: {err.msg}", str(path)) from err
    else:
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as err:
            raise make_error("<toml>", str(err), str(path)) from err
    if not isinstance(data, dict):
        raise make_error("<top>", f"expected a table, got {type(data).__name__}", str(path))
    return data


class TableReader:
    """Typed access to one table that names the dotted key on every failure."""

    def __init__(
        self, data: Mapping[str, Any], prefix: str, source: str | None, make_error: ErrorFactory
    ) -> None:
        self.data = data
        self.prefix = prefix
        self.source = source
        self.make_error = make_error

    def key(self, name: str) -> str:
        """The dotted key of ``name`` in this table."""
        return f"{self.prefix}{name}"

    def fail(self, name: str, reason: str) -> KeyedValueError:
        """The error for ``name`` (raise it)."""
        return self.make_error(self.key(name), reason, self.source)

    def check_keys(self, allowed: Sequence[str]) -> None:
        """Refuse any key not in ``allowed`` (a typo must not be silently ignored)."""
        for k in self.data:
            if k not in allowed:
                raise self.fail(str(k), f"unknown field (allowed: {', '.join(allowed)})")

    def has(self, name: str) -> bool:
        """Whether the table holds ``name``."""
        return name in self.data

    def raw(self, name: str, default: Any = _MISSING) -> Any:
        """The untyped value; missing without a default is an error."""
        if name not in self.data:
            if default is _MISSING:
                raise self.fail(name, "missing")
            return default
        return self.data[name]

    def table(self, name: str, *, required: bool = True) -> TableReader:
        """A sub-table (an empty one when not required and absent)."""
        value = self.raw(name, _MISSING if required else {})
        if not isinstance(value, Mapping):
            raise self.fail(name, f"expected a table, got {type(value).__name__}")
        return TableReader(value, f"{self.key(name)}.", self.source, self.make_error)

    def tables(self, name: str) -> list[TableReader]:
        """An array of tables (``[[name]]``), each with its index in the dotted key."""
        value = self.raw(name)
        if not isinstance(value, list) or not all(isinstance(v, Mapping) for v in value):
            raise self.fail(name, "expected an array of tables")
        return [
            TableReader(v, f"{self.key(name)}[{i}].", self.source, self.make_error)
            for i, v in enumerate(value)
        ]

    def number(self, name: str, default: float | None = None, **bounds: Any) -> float:
        """A finite number within ``bounds`` (the keywords of :meth:`check_number`)."""
        return self.check_number(name, self.raw(name, _MISSING if default is None else default), **bounds)

    def check_number(
        self,
        name: str,
        value: Any,
        *,
        positive: bool = False,
        nonneg: bool = False,
        allow_inf: bool = False,
        lo: float | None = None,
        hi: float | None = None,
        lo_open: bool = False,
    ) -> float:
        """Validate ``value`` as the number ``name`` (booleans are not numbers).

        ``positive`` is ``lo=0, lo_open=True``, ``nonneg`` is ``lo=0``; ``hi`` is inclusive.
        """
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise self.fail(name, f"expected a number, got {value!r}")
        x = float(value)
        if math.isnan(x) or (math.isinf(x) and not allow_inf):
            raise self.fail(name, f"must be finite, got {x}")
        if positive and x <= 0.0:
            raise self.fail(name, f"must be > 0, got {x}")
        if nonneg and x < 0.0:
            raise self.fail(name, f"must be >= 0, got {x}")
        if lo is not None and (x < lo or (lo_open and x == lo)):
            raise self.fail(name, f"must be {'>' if lo_open else '>='} {lo}, got {x}")
        if hi is not None and x > hi:
            raise self.fail(name, f"must be <= {hi}, got {x}")
        return x

    def integer(
        self, name: str, default: int | None = None, *, lo: int | None = None, hi: int | None = None
    ) -> int:
        """An integer within ``[lo, hi]`` when given."""
        value = self.raw(name, _MISSING if default is None else default)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.fail(name, f"expected an integer, got {value!r}")
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            raise self.fail(name, f"must be in [{lo}, {hi}], got {value}")
        return value

    def vector(
        self,
        name: str,
        length: int | None = None,
        default: Sequence[float] | None = None,
        *,
        positive: bool = False,
        nonneg: bool = False,
        allow_inf: bool = False,
        scalar_ok: bool = False,
    ) -> FloatArray:
        """A read-only array of ``length`` numbers (None: any length; ``scalar_ok``: one number means all)."""
        value = self.raw(name, _MISSING if default is None else list(default))
        if (
            scalar_ok
            and length is not None
            and isinstance(value, int | float)
            and not isinstance(value, bool)
        ):
            value = [value] * length
        if not isinstance(value, list):
            raise self.fail(name, f"expected a list of {length or 'some'} numbers, got {value!r}")
        if length is not None and len(value) != length:
            raise self.fail(name, f"expected {length} values, got {len(value)}")
        out = [
            self.check_number(f"{name}[{i}]", v, positive=positive, nonneg=nonneg, allow_inf=allow_inf)
            for i, v in enumerate(value)
        ]
        return frozen_array(out)

    def string(self, name: str, choices: Sequence[str] | None = None, default: str | None = None) -> str:
        """A string, optionally one of ``choices``."""
        value = self.raw(name, _MISSING if default is None else default)
        if not isinstance(value, str):
            raise self.fail(name, f"expected a string, got {value!r}")
        if choices is not None and value not in choices:
            raise self.fail(name, f"must be one of {', '.join(choices)}, got {value!r}")
        return value

    def boolean(self, name: str, default: bool | None = None) -> bool:
        """``true`` or ``false`` (not 0/1, not a string)."""
        value = self.raw(name, _MISSING if default is None else default)
        if not isinstance(value, bool):
            raise self.fail(name, f"expected true or false, got {value!r}")
        return value

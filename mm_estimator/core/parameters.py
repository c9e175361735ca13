"""Parameter declarations: a parameter's name, type, default, one-line doc, check, run-time change.

The core declares its model kinds' parameters with these (:mod:`mm_estimator.core.kinds`); the
schema (:mod:`mm_estimator.config.schema`) gathers them, with its own blocks, into the one parameter
schema from which the reader, the node's descriptors and the README tables are made.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Collection
from dataclasses import dataclass
from enum import Enum
from typing import Any


class ConfigError(ValueError):
    """A bad parameter: the message names it and says how to fix it."""


class Type(Enum):
    """The ROS 2 parameter type of a declaration (``entries``: numbers or expression strings)."""

    STRING = 'string'
    DOUBLE = 'double'
    INTEGER = 'integer'
    BOOL = 'bool'
    STRING_ARRAY = 'string[]'
    DOUBLE_ARRAY = 'double[]'
    DOUBLE_OR_ARRAY = 'double or double[]'
    ENTRIES = 'double[] or string[]'


class _Required:
    def __repr__(self) -> str:
        return 'required'


REQUIRED: Any = _Required()
"""The default of a parameter that must be given."""

Check = Callable[[Any], str]
"""A value check: '' when the value is fine, else what is wrong (e.g. 'must be positive, got -1')."""


def positive(value: Any) -> str:
    return '' if value > 0 else f'must be positive, got {value!r}'


def non_negative(value: Any) -> str:
    return '' if value >= 0 else f'must be >= 0, got {value!r}'


@dataclass(frozen=True)
class Parameter:
    """One declared parameter of a block."""

    name: str
    type: Type
    default: Any = REQUIRED
    doc: str = ''
    choices: Collection[str] = ()
    """The allowed values (empty: any); may be a live view of a registry (the message types)."""
    check: Check | None = None
    dynamic: bool = False
    shown_default: str | None = None
    """How the README shows a default that depends on other parameters (e.g. '1/J')."""

    def coerce(self, full: str, value: Any) -> Any:
        """The value as its declared type; ConfigError naming ``full`` when it is not one."""
        t = self.type
        if t is Type.STRING:
            if not isinstance(value, str):
                raise ConfigError(f'parameter {full} must be a string, got {value!r}')
        elif t is Type.DOUBLE:
            if not _is_number(value) or not math.isfinite(value):
                raise ConfigError(f'parameter {full} must be a finite number, got {value!r}')
            value = float(value)
        elif t is Type.INTEGER:
            if not _is_number(value) or not math.isfinite(value) or not float(value).is_integer():
                raise ConfigError(f'parameter {full} must be an integer, got {value!r}')
            value = int(value)
        elif t is Type.BOOL:
            if not isinstance(value, bool):
                raise ConfigError(f'parameter {full} must be true or false, got {value!r}')
        elif t is Type.STRING_ARRAY:
            if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
                raise ConfigError(f'parameter {full} must be a list of strings, got {value!r}')
            if len(set(value)) != len(value):
                raise ConfigError(f'parameter {full} has duplicate entries: {list(value)}')
            value = tuple(value)
        elif t is Type.DOUBLE_ARRAY:
            if not isinstance(value, (list, tuple)) or not all(_is_number(v) for v in value):
                raise ConfigError(f'parameter {full} must be a list of numbers, got {value!r}')
            if not all(math.isfinite(v) for v in value):
                raise ConfigError(f'parameter {full} must hold finite numbers, got {list(value)}')
            value = tuple(float(v) for v in value)
        elif t is Type.DOUBLE_OR_ARRAY:
            value = _double_or_array(full, value)
        else:
            if not isinstance(value, (list, tuple)) or not all(
                isinstance(v, str) or _is_number(v) for v in value
            ):
                raise ConfigError(
                    f'parameter {full} must be a list of numbers or expressions, got {value!r}'
                )
            value = list(value)
        if self.choices and value not in self.choices:
            raise ConfigError(f'parameter {full} is {value!r}; allowed: {", ".join(self.choices)}')
        if self.check is not None:
            problem = self.check(value)
            if problem:
                raise ConfigError(f'parameter {full} {problem}')
        return value


def _double_or_array(full: str, value: Any) -> float | tuple[float, ...]:
    """A finite number, or a non-empty list of finite numbers (a tuple)."""
    if _is_number(value) and math.isfinite(value):
        return float(value)
    if (
        isinstance(value, (list, tuple))
        and value
        and all(_is_number(v) and math.isfinite(v) for v in value)
    ):
        return tuple(float(v) for v in value)
    raise ConfigError(
        f'parameter {full} must be a finite number or a list of finite numbers, got {value!r}'
    )


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)

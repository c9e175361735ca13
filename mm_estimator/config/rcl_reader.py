"""A parameters file read as rcl reads it (rcl_yaml_param_parser), so that replay sees what the node sees.

PyYAML resolves scalars by YAML 1.1 (``1e-9`` is a string there, ``12:30`` the integer 750, ``1_000`` the
integer 1000); rcl types each scalar itself, in this order (rcl_yaml_param_parser's ``get_value``):

1. an explicit ``!!str`` tag: a string;
2. a quoted scalar ('...' or "..."): a string;
3. ``y Y yes Yes YES true True TRUE on On ON`` and ``n N no No NO false False FALSE off Off OFF``: a bool;
4. what C's ``strtol(value, 0)`` consumes whole without overflow: an integer (so ``010`` is 8, ``0x1F``
   31);
5. what ``strtod`` consumes whole without ERANGE: a double (``1e-9``, ``.5``, ``08``, ``inf``, ``0x1p3``;
   ``1e400`` and ``1e-310`` are out of range), and ``.inf``, ``-.Inf``, ``.nan`` ... as YAML writes them;
6. anything else (``null``, ``~``, ``1_000``, ``12:30``): a string.

A list must hold one type; aliases and empty values are errors, as in rcl.  One deliberate difference:
the plain scalars ``y Y n N`` are read as strings, because the node rewrites a file that has them into a
quoted copy before rcl reads it (see :mod:`mm_estimator.config.rcl_yaml`), so that ``state: [x, y]``
means the state y for the node and for replay alike.
"""

from __future__ import annotations

import math
import re
import sys
from typing import Any

import yaml

YAML11_ONLY_BOOLEANS = frozenset(('y', 'Y', 'n', 'N'))
"""Plain scalars rcl reads as booleans but the node's quoted copy (and so this reader) as strings."""

_TRUE = frozenset(('Y', 'y', 'yes', 'Yes', 'YES', 'true', 'True', 'TRUE', 'on', 'On', 'ON'))
_FALSE = frozenset(('N', 'n', 'no', 'No', 'NO', 'false', 'False', 'FALSE', 'off', 'Off', 'OFF'))
_YAML_SPECIAL = frozenset(
    (
        '.nan',
        '.NaN',
        '.NAN',
        '.inf',
        '.Inf',
        '.INF',
        '+.inf',
        '+.Inf',
        '+.INF',
        '-.inf',
        '-.Inf',
        '-.INF',
    )
)
_STR_TAG = 'tag:yaml.org,2002:str'
_IMPLICIT = '!implicit'
_SPACE = r'[ \t\n\v\f\r]*'
_INT = re.compile(_SPACE + r'([+-]?)(0[xX][0-9a-fA-F]+|0[0-7]*|[1-9][0-9]*)')
_DEC = re.compile(_SPACE + r'[+-]?([0-9]+\.?[0-9]*|\.[0-9]+)([eE][+-]?[0-9]+)?')
_HEX = re.compile(
    _SPACE + r'([+-]?)0[xX]([0-9a-fA-F]+\.?[0-9a-fA-F]*|\.[0-9a-fA-F]+)([pP][+-]?[0-9]+)?'
)
_WORD = re.compile(_SPACE + r'([+-]?)(inf|infinity|nan(\([0-9A-Za-z_]*\))?)', re.IGNORECASE)
_INT64 = (-(2**63), 2**63 - 1)
_TYPE_NAMES = {bool: 'bool', int: 'integer', float: 'double', str: 'string'}


class RclYamlError(ValueError):
    """A file rcl's parameter parser refuses; the message says where (line numbers from 1)."""


class _Loader(yaml.SafeLoader):  # type: ignore[misc, unused-ignore]
    """PyYAML's parser and composer; implicit (untagged) scalars keep a marker tag instead of YAML 1.1's."""

    def resolve(self, kind: Any, value: Any, implicit: Any) -> str:
        if kind is yaml.ScalarNode:
            return _IMPLICIT
        return str(super().resolve(kind, value, implicit))


def _strtol(value: str) -> int | None:
    m = _INT.fullmatch(value)
    if m is None:
        return None
    sign, digits = m.groups()
    if digits[:2] in ('0x', '0X'):
        v = int(digits[2:], 16)
    elif digits[0] == '0' and len(digits) > 1:
        v = int(digits[1:], 8)
    else:
        v = int(digits)
    v = -v if sign == '-' else v
    return v if _INT64[0] <= v <= _INT64[1] else None  # overflow: ERANGE


def _strtod(value: str) -> float | None:
    """C's strtod consuming the whole value without ERANGE: glibc reports overflow, and underflow (a result
    below the smallest normal double) unless the result is exact (a hexadecimal subnormal can be)."""
    m = _WORD.fullmatch(value)
    if m is not None:
        v = float('nan') if m.group(2).lower().startswith('nan') else float('inf')
        return -v if m.group(1) == '-' else v
    m = _DEC.fullmatch(value)
    if m is not None:
        v = float(value)
        exact = not any(c in '123456789' for c in m.group(1))  # zero; a decimal subnormal never is
    else:
        m = _HEX.fullmatch(value)
        if m is None:
            return None
        try:
            v = float.fromhex(value.strip())
        except OverflowError:
            return None
        exact = _exact_hex(m.group(2), m.group(3), v)
    if abs(v) == math.inf or (abs(v) < sys.float_info.min and not exact):
        return None
    return v


def _exact_hex(digits: str, exponent: str | None, v: float) -> bool:
    """Whether a hexadecimal float's value M 2^e is exactly v (checked only where it matters: below the
    smallest normal double, where v = a 2^-1074)."""
    if abs(v) >= sys.float_info.min:
        return True
    whole, _, frac = digits.partition('.')
    M = int(whole + frac or '0', 16)
    if M == 0 or v == 0.0:
        return M == 0
    shift = int(exponent[1:] if exponent else '0') - 4 * len(frac) + 1074
    a = int(math.ldexp(abs(v), 1074))
    if shift >= 0:
        return shift < 64 and M << shift == a
    return -shift < 4 * len(digits) + 64 and M % (1 << -shift) == 0 and M >> -shift == a


def scalar(value: str, style: str | None, tag: str) -> bool | int | float | str:
    """One scalar as rcl types it (see the module docstring); plain y / Y / n / N stay strings."""
    if tag == _STR_TAG or style in ("'", '"'):
        return value
    if value in YAML11_ONLY_BOOLEANS and style is None:
        return value
    if value in _TRUE:
        return True
    if value in _FALSE:
        return False
    i = _strtol(value)
    if i is not None:
        return i
    if value in _YAML_SPECIAL:
        v = float('nan') if 'nan' in value.lower() else float('inf')
        return -v if value.startswith('-') else v
    d = _strtod(value)
    return value if d is None else d


def _value(node: yaml.Node) -> Any:
    line = node.start_mark.line + 1
    if isinstance(node, yaml.ScalarNode):
        if node.value == '' and node.style is None and node.tag == _IMPLICIT:
            raise RclYamlError(f'no value at line {line}')
        return scalar(node.value, node.style, node.tag)
    if isinstance(node, yaml.MappingNode):
        out: dict[str, Any] = {}
        for key, value in node.value:
            if not isinstance(key, yaml.ScalarNode):
                raise RclYamlError(f'a key at line {key.start_mark.line + 1} is not a plain name')
            out[key.value] = _value(value)
        return out
    items: list[Any] = []
    for item in node.value:
        if not isinstance(item, yaml.ScalarNode):
            raise RclYamlError(
                f'line {item.start_mark.line + 1}: a list parameter holds numbers, booleans or '
                'strings, not lists or blocks'
            )
        v = _value(item)
        if items and type(v) is not type(items[0]):
            raise RclYamlError(
                f'line {item.start_mark.line + 1}: every entry of a list parameter must have the '
                f'same type: {v!r} is a {_TYPE_NAMES[type(v)]} among {_TYPE_NAMES[type(items[0])]}s '
                '(write 1.0, not 1, among doubles; quote strings that look like numbers)'
            )
        items.append(v)
    return items


def load_rcl_yaml(text: str) -> Any:
    """The document of a parameters file, its scalars typed as rcl types them.

    Raises yaml.YAMLError for what is not YAML and RclYamlError for what rcl refuses (aliases, empty
    values, lists of mixed types or of lists)."""
    for event in yaml.parse(text, Loader=_Loader):
        if isinstance(event, yaml.AliasEvent):
            line = '?' if event.start_mark is None else event.start_mark.line + 1
            raise RclYamlError(f'line {line}: rcl does not support YAML aliases (*{event.anchor})')
    node = yaml.compose(text, Loader=_Loader)
    return None if node is None else _value(node)

"""The README's parameter tables, made from the schema's declarations.

``python -m mm_estimator.config.docs`` prints them; ``python -m mm_estimator.config.docs README.md``
rewrites the part of README.md between the markers below (the test suite fails when they differ).
"""

from __future__ import annotations

import sys
from pathlib import Path

from mm_estimator.config.schema import (
    BANK,
    MEASUREMENT,
    MODEL,
    MODEL_KINDS,
    NODE,
    ORIENTATION_SOURCE,
    OUTPUT,
    REQUIRED,
    VALIDATION,
    Block,
    Parameter,
)
from mm_estimator.io.message_types import CHILD, MESSAGE_TYPES

BEGIN = '<!-- parameter tables: generated from mm_estimator/config/schema.py by `python -m mm_estimator.config.docs README.md` -->'
END = '<!-- end of the generated parameter tables -->'


def _default(p: Parameter) -> str:
    if p.shown_default is not None:
        return p.shown_default
    if p.default is REQUIRED:
        return 'required'
    value = p.default
    if isinstance(value, bool):
        return f'`{str(value).lower()}`'
    if isinstance(value, tuple):
        return '`[' + ', '.join(map(str, value)) + ']`'
    if value == '':
        return "`''`"
    return f'`{value}`'


def _type(p: Parameter) -> str:
    text = p.type.value
    if p.choices:
        text += ': ' + ' \\| '.join(f'`{c}`' for c in p.choices)
    return text


def block_table(block: Block, prefix: str = '') -> str:
    """One markdown table: parameter, type, default, whether it can change at run time, meaning."""
    lines = ['| parameter | type | default | run time | meaning |', '|---|---|---|---|---|']
    for p in block.parameters:
        name = f'`{prefix}{p.name}`'
        run_time = 'yes' if p.dynamic else ''
        lines.append(f'| {name} | {_type(p)} | {_default(p)} | {run_time} | {p.doc} |')
    return '\n'.join(lines)


def message_type_table() -> str:
    """One markdown table of the registered message types (:mod:`mm_estimator.io.message_types`):
    the measurable vectors with their components, covariance block and frame; the orientation."""
    lines = [
        '| type | fields (`noise: message` covariance; frame) | orientation source | what it is |',
        '|---|---|---|---|',
    ]
    for mt in MESSAGE_TYPES.values():
        fields = []
        for path, f in mt.vectors.items():
            text = f'`{path}.{{{",".join(f.components)}}}`'
            notes = [f'`{f.covariance}`' if f.covariance else 'no covariance']
            if f.frame == CHILD:
                notes.append('`child_frame_id`')
            fields.append(f'{text} ({"; ".join(notes)})')
        orientation = f'`{mt.orientation}`' if mt.orientation else ''
        lines.append(f'| `{mt.name}` | {"<br>".join(fields)} | {orientation} | {mt.doc} |')
    return '\n'.join(lines)


def parameter_tables() -> str:
    """Every block's table, with headings, in the README's order."""
    parts = [BEGIN, '']
    for title, block, prefix in (
        ('Bank', BANK, ''),
        ('Outputs: `output.*`', OUTPUT, 'output.'),
        ('Models: `model.<name>.*`', MODEL, ''),
    ):
        parts += [f'### {title}', '', block_table(block, prefix), '']
    kinds = list(MODEL_KINDS.values())
    for i, kind in enumerate(kinds):
        block, note = kind.block, ''
        for base in kinds[:i]:  # a kind that extends an earlier one lists only its own keys
            n = len(base.block.parameters)
            if n < len(block.parameters) and block.parameters[:n] == base.block.parameters:
                block = Block(block.title, block.prefix, block.parameters[n:])
                note = f'Every key of `kind: {base.name}`, and:\n\n'
        parts += [f'#### `kind: {kind.name}`: {kind.doc}', '', note + block_table(block), '']
    for title, block, prefix in (
        ('Measurements: `measurement.<name>.*`', MEASUREMENT, ''),
        ('Orientation sources: `orientation_source.<name>.*`', ORIENTATION_SOURCE, ''),
        ('Online whiteness: `validation.*`', VALIDATION, 'validation.'),
        ('Node: `node.*` (read by the node only)', NODE, 'node.'),
    ):
        parts += [f'### {title}', '', block_table(block, prefix), '']
        if block is MEASUREMENT:
            parts += ['#### Message types', '', message_type_table(), '']
    parts.append(END)
    return '\n'.join(parts)


def readme_with_tables(text: str) -> str:
    """``text`` (the README) with its generated part replaced by :func:`parameter_tables`."""
    if BEGIN not in text or END not in text:
        raise ValueError(f'the README lacks the markers {BEGIN!r} ... {END!r}')
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    return head + parameter_tables() + tail


def main(argv: list[str]) -> int:
    if not argv:
        print(parameter_tables())
        return 0
    path = Path(argv[0])
    path.write_text(readme_with_tables(path.read_text()))
    return 0


if __name__ == '__main__':
    sys.exit(main(sys.argv[1:]))

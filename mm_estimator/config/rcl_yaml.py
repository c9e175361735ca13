"""Parameters files as rcl reads them: YAML 1.1 booleans (plain y / n), rcl's error hints, quoted copies."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import yaml

from mm_estimator.config.params import QuotingDumper, quoted
from mm_estimator.config.rcl_reader import YAML11_ONLY_BOOLEANS, RclYamlError, load_rcl_yaml


def rcl_hint(error: str) -> str:
    """A hint for rcl's YAML errors: its parser reads unquoted y, n, yes, no, on, off as booleans (YAML 1.1)."""
    if "Value type 'bool'" in error:
        return (
            '\nhint: ROS parameter files follow YAML 1.1, where unquoted y, n, yes, no, on and off are '
            'booleans; quote such names, e.g. state: [x, "y", vx, vy]'
        )
    if 'Sequence should be of same type' in error:
        return '\nhint: every entry of a list parameter must have the same type (write 1.0, not 1, among doubles)'
    return ''


def yaml11_booleans(text: str) -> list[str]:
    """The plain (unquoted) scalars y / Y / n / N of a YAML document, e.g. the state name y in [x, y]."""
    found: list[str] = []

    def walk(node: Any) -> None:
        if isinstance(node, yaml.ScalarNode):
            if node.style is None and node.value in YAML11_ONLY_BOOLEANS:
                found.append(f'{node.value!r} at line {node.start_mark.line + 1}')
        elif isinstance(node, yaml.SequenceNode):
            for item in node.value:
                walk(item)
        elif isinstance(node, yaml.MappingNode):
            for key, value in node.value:
                walk(key)
                walk(value)

    walk(yaml.compose(text))
    return found


def quote_params_files(argv: Sequence[str], tmpdir: str) -> tuple[list[str], list[str]]:
    """Rewrite ``--params-file FILE`` arguments whose FILE has plain y / n scalars into a quoted copy.

    rcl would read them as booleans (and reject ``state: [x, y]`` as a mixed list), whereas replay reads
    them as strings; the copy makes the node read the file exactly as replay does.  Returns the new argv
    and one note per rewritten file.
    """

    out, notes = list(argv), list[str]()
    for i, arg in enumerate(out[:-1]):
        if arg != '--params-file':
            continue
        path = out[i + 1]
        try:
            text = open(path).read()
            found = yaml11_booleans(text)
            doc = load_rcl_yaml(text)  # as rcl types it, so that the copy changes only the y / n
        except (OSError, yaml.YAMLError, RclYamlError):
            continue  # rcl reports it
        if not found or not isinstance(doc, Mapping):
            continue
        copy = os.path.join(tmpdir, f'{len(notes)}_{os.path.basename(path)}')
        _dumpquoted(copy, doc)
        out[i + 1] = copy
        notes.append(
            f'params file {path}: unquoted {", ".join(found[:5])}{" ..." if len(found) > 5 else ""} '
            f'read as strings, as replay reads them (rcl alone would read them as booleans; '
            f'quote them to silence this note)'
        )
    return out, notes


def _dumpquoted(path: Any, doc: Any) -> None:
    """Write a parameters document with every string value double-quoted (as params.write_params_file)."""

    Path(path).write_text(
        yaml.dump(
            quoted(doc),
            Dumper=QuotingDumper,
            sort_keys=False,
            default_flow_style=None,
            width=10**6,
        )
    )

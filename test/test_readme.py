"""The README's parameter tables are the schema's: generated from its declarations, never edited by hand."""

from __future__ import annotations

from pathlib import Path

from mm_estimator.config import docs
from mm_estimator.config.params import load_params_file
from mm_estimator.config.schema import MODEL_KINDS, declaration

ROOT = Path(__file__).resolve().parents[1]


def test_readme_parameter_tables_equal_the_schema():
    text = (ROOT / 'README.md').read_text()
    assert docs.readme_with_tables(text) == text, (
        'the README parameter tables differ from mm_estimator/config/schema.py; '
        'run: python -m mm_estimator.config.docs README.md'
    )


def test_every_bundled_parameter_is_declared_once():
    for path in sorted((ROOT / 'config').glob('*.yaml')):
        for name in load_params_file(path):
            assert declaration(name) is not None, (
                f'{path.name}: {name} is not declared in the schema'
            )
    tables = docs.parameter_tables()
    for kind in MODEL_KINDS:
        assert f'`kind: {kind}`' in tables


def test_a_changed_declaration_shows_in_the_tables(monkeypatch):
    """The check above could fail: a doc changed in the schema changes the generated tables."""
    from dataclasses import replace

    from mm_estimator.config import schema

    before = docs.parameter_tables()
    changed = schema.Block(
        schema.OUTPUT.title,
        schema.OUTPUT.prefix,
        (replace(schema.OUTPUT.parameters[0], doc='another text'),) + schema.OUTPUT.parameters[1:],
    )
    monkeypatch.setattr(docs, 'OUTPUT', changed)
    after = docs.parameter_tables()
    assert after != before and 'another text' in after

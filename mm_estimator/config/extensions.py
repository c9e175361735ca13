"""Extensions: modules outside this package that declare model kinds or message types, loaded at start-up.

A kind (:func:`mm_estimator.core.kinds.register`) or a message type
(:func:`mm_estimator.io.message_types.register_message_type`) declared in a module of one's own is found
in two ways, both before a configuration is read (:func:`mm_estimator.config.params.parse_config` calls
:func:`load`, so the node and every offline command see the same kinds):

* the top-level parameter ``extensions: [module, module:function, ...]``: each module is imported, and a
  ``:function`` (no arguments) called after it, on every parse (it must be idempotent: registering what
  is already registered is nothing to do);
* the entry points of the group ``mm_estimator.extensions`` of every installed distribution
  (``[project.entry-points."mm_estimator.extensions"] my_kinds = "my_pkg.kinds:register"``), each
  loaded once per process; a callable is called.

A module that cannot be imported, a missing function or one that raises is a start-up error naming the
parameter (or the entry point) and the module.
"""

from __future__ import annotations

import importlib
import importlib.metadata
from collections.abc import Iterable
from typing import Any

from mm_estimator.core.parameters import ConfigError

GROUP = 'mm_estimator.extensions'
"""The entry-point group of the extensions."""

_entry_points_loaded = False


def load(modules: Iterable[str] = (), parameter: str = 'extensions') -> None:
    """The installed entry points (once), then each of ``modules`` (``module`` or ``module:function``)."""
    global _entry_points_loaded
    if not _entry_points_loaded:
        _entry_points_loaded = True
        for ep in importlib.metadata.entry_points(group=GROUP):
            _run(f'entry point {ep.name} = {ep.value!r} (group {GROUP})', ep.load)
    for ref in modules:
        _run(f'parameter {parameter}: {ref!r}', lambda ref=ref: _resolve(str(ref)))


def _resolve(ref: str) -> Any:
    module, _, attr = ref.partition(':')
    if not module or not all(part.isidentifier() for part in module.split('.')):
        raise ValueError('not a module name (module or module:function)')
    obj: Any = importlib.import_module(module)
    for part in attr.split('.') if attr else ():
        obj = getattr(obj, part)
    return obj


def _run(what: str, get: Any) -> None:
    try:
        obj = get()
        if callable(obj):
            obj()
    except Exception as exc:  # noqa: BLE001  any failure of an extension is a start-up error naming it
        raise ConfigError(f'{what} cannot be loaded: {type(exc).__name__}: {exc}') from exc

"""Model kinds, each declared once: :class:`ModelKind`, registered with :func:`register`.

A declaration holds the kind's name, its one-line doc, its parameters (the schema's declarations, under
``model.<name>.``), how their values make its spec, and either

* a linear kind: its builder ``builder(model name, spec) -> MotionModel`` (its F, Q, and the linear
  kernel's closed form when it has one: :class:`~mm_estimator.core.models.MonomialForm`,
  :class:`~mm_estimator.core.models.TurnForm`), or
* a linear kind given by its :class:`Linear` dynamics: the states, the packed parameters and the
  compiled F(T), Q(T) (the linear kernel calls it by address: a new linear kind needs no kernel edit), or
* an EKF member: its :class:`EKF` dynamics: the states, the packed parameters (ints and reals, each an
  array of its own explicit length), the derived quantities with their compiled gradients, the angle
  states and the compiled transition (f, F, Q) (signature in :mod:`mm_estimator.core.dispatch`).

Registering gives everything else: the kind's code (its transition's, for the compiled kernels'
dispatch: an unknown code is an error status there), its builder, the schema's table
(:data:`mm_estimator.config.schema.MODEL_KINDS` is a view of :data:`KINDS`) and so the README's.
The built-in kinds are declared in :mod:`mm_estimator.core.model_kinds` (imported below, in the
README's order); a kind declared elsewhere (a test's) is registered the same way.  :data:`KINDS` is
iterable (registration order): what a warm-up compiles for.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from mm_estimator.core import dispatch
from mm_estimator.core.models import CompiledForm, MotionModel
from mm_estimator.core.nonlinear import (
    Derived,
    NonlinearModel,
    compiled_transition,
    linearised,
)
from mm_estimator.core.parameters import Parameter

Builder = Callable[[str, Mapping[str, Any]], MotionModel]
DerivedTable = Mapping[str, tuple[dispatch.Compiled, int]]
"""Derived quantity name -> (the registered compiled quantity, the slot k of its first state)."""


def derived_quantity(name: str, fn: Any) -> dispatch.Compiled:
    """Register a compiled derived quantity ``fn(x, k, a, b, g) -> q(x)`` (∇q into g); returns it with its
    code (what a kind's ``derived`` table names)."""
    return dispatch.add_derived(name, fn)


@dataclass(frozen=True)
class EKF:
    """The dynamics of an EKF kind (module docstring); each callable takes the kind's spec."""

    transition: Any
    """The compiled f, F, Q: ``fq(x, T, ints, reals, f, F, Q, s1, s2)`` (:mod:`~mm_estimator.core.dispatch`)."""
    states: Callable[[Mapping[str, Any]], tuple[str, ...]]
    packed: Callable[[Mapping[str, Any]], tuple[Sequence[int], Sequence[float]]]
    """The transition's ``ints`` and ``reals`` (ValueError naming the parameter for a bad spec)."""
    derived: DerivedTable | Callable[[Mapping[str, Any]], DerivedTable] = field(
        default_factory=dict
    )
    angles: tuple[str, ...] = ()
    """The states and derived quantities that are angles (wrapped to [−π, π))."""


@dataclass(frozen=True)
class Linear:
    """The dynamics of a linear kind given by its compiled F(T), Q(T) (module docstring): the linear
    kernel calls it by address, as the EKF kernel calls an EKF kind's transition."""

    transition: Any
    """The compiled F, Q: ``fq(T, ints, reals, F, Q)`` (:mod:`~mm_estimator.core.dispatch`)."""
    states: Callable[[Mapping[str, Any]], tuple[str, ...]]
    packed: Callable[[Mapping[str, Any]], tuple[Sequence[int], Sequence[float]]]
    """The transition's ``ints`` and ``reals`` (ValueError naming the parameter for a bad spec)."""


@dataclass(frozen=True)
class ModelKind:
    """One model kind's declaration (module docstring)."""

    name: str
    doc: str
    parameters: tuple[Parameter, ...]
    builder: Builder | None = None
    """A linear kind's builder (an EKF kind's, or a :class:`Linear` kind's, is made from its dynamics)."""
    spec: Callable[[Mapping[str, Any]], dict[str, Any]] = dict
    """The builder's spec from the values of the kind's parameters (by declared name)."""
    ekf: EKF | None = None
    linear: Linear | None = None
    example: Mapping[str, Any] = field(default_factory=dict)
    """A spec that builds (what tests and the warm-up build every registered kind with)."""
    code: int = -1
    """An EKF or :class:`Linear` kind's code, assigned by :func:`register`: its transition's in the
    compiled dispatch (a kind with a builder: −1, its model carries the linear kernel's form)."""
    compiled: dispatch.Compiled | None = None

    def build(self, name: str, spec: Mapping[str, Any]) -> MotionModel:
        """A model of this kind named ``name`` from its spec."""
        if self.builder is not None:
            return self.builder(name, spec)
        if self.linear is not None:
            return _build_linear(self, name, spec)
        return _build_ekf(self, name, spec)


def _build_linear(kind: ModelKind, name: str, spec: Mapping[str, Any]) -> MotionModel:
    lin, c = kind.linear, kind.compiled
    assert lin is not None and c is not None
    states = tuple(lin.states(spec))
    ints, reals = lin.packed(spec)
    form = CompiledForm(c, tuple(int(v) for v in ints), tuple(float(v) for v in reals))
    n = len(states)
    ia, ra = np.array(form.ints, np.int64), np.array(form.reals, float)

    def discretise(dt: float) -> tuple[np.ndarray, np.ndarray]:
        F, Q = np.zeros((n, n)), np.zeros((n, n))
        lin.transition(float(dt), ia, ra, F, Q)
        return F, Q

    return MotionModel(
        name,
        kind.name,
        states,
        discretise,
        np.zeros(n),
        100.0 * np.eye(n),
        spec=dict(spec),
        form=form,
    )


def _build_ekf(kind: ModelKind, name: str, spec: Mapping[str, Any]) -> NonlinearModel:
    ekf, c = kind.ekf, kind.compiled
    assert ekf is not None and c is not None
    states = tuple(ekf.states(spec))
    ints, reals = ekf.packed(spec)
    ints = tuple(int(v) for v in ints)
    reals = tuple(float(v) for v in reals)
    table = ekf.derived(spec) if callable(ekf.derived) else ekf.derived
    tr = compiled_transition(c, ints, reals)
    n = len(states)
    return NonlinearModel(
        name,
        kind.name,
        states,
        linearised(tr, np.zeros(n)),
        np.zeros(n),
        100.0 * np.eye(n),
        spec=dict(spec),
        transition=tr,
        derived={q: Derived(d, k) for q, (d, k) in table.items()},
        angles=tuple(ekf.angles),
        ekf_kind=c,
        ekf_ints=ints,
        ekf_reals=reals,
    )


class Registry(Mapping[str, ModelKind]):
    """Every registered model kind by name, in registration order."""

    def __init__(self) -> None:
        self._kinds: dict[str, ModelKind] = {}

    def __getitem__(self, name: str) -> ModelKind:
        return self._kinds[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._kinds)

    def __len__(self) -> int:
        return len(self._kinds)

    def register(self, kind: ModelKind) -> ModelKind:
        """Add a kind; returns it with its code (and, for an EKF kind, its registered transition)."""
        if kind.name in self._kinds:
            raise ValueError(f'model kind {kind.name} is registered twice')
        if sum(v is not None for v in (kind.builder, kind.ekf, kind.linear)) != 1:
            raise ValueError(
                f'model kind {kind.name}: give one of a builder, EKF dynamics or Linear dynamics'
            )
        if kind.ekf is not None:
            c = dispatch.add_transition(kind.name, kind.ekf.transition)
            kind = replace(kind, code=c.code, compiled=c)
        elif kind.linear is not None:
            c = dispatch.add_linear(kind.name, kind.linear.transition)
            kind = replace(kind, code=c.code, compiled=c)
        self._kinds[kind.name] = kind
        return kind

    def unregister(self, name: str) -> None:
        """Remove a kind (its code becomes unknown to the kernels)."""
        kind = self._kinds.pop(name)
        if kind.compiled is not None:
            dispatch.remove(kind.compiled)

    def ekf_kinds(self) -> tuple[ModelKind, ...]:
        return tuple(k for k in self._kinds.values() if k.ekf is not None)


KINDS = Registry()
"""The registry of model kinds."""


def register(kind: ModelKind) -> ModelKind:
    """Register a model kind (:meth:`Registry.register`)."""
    return KINDS.register(kind)


def build_model(name: str, kind: str, spec: Mapping[str, Any]) -> MotionModel:
    """A model of the registered kind ``kind`` from its spec (see the README's parameter tables)."""
    if kind not in KINDS:
        raise ValueError(f'unknown kind {kind!r}; allowed: {", ".join(KINDS)}')
    return KINDS[kind].build(name, spec)


from mm_estimator.core import model_kinds as _builtin  # noqa: E402, F401  the built-in kinds register
from mm_estimator.core import omnidirectional as _omnidirectional  # noqa: E402, F401  robot_localization's kind

"""The compiled kernels' dispatch to the registered kinds' functions, by code: nothing here knows a kind.

A kind's compiled transition (f, F, Q), a linear kind's compiled (F, Q)(T) and a derived quantity's
q(x), ∇q(x) are registered here (:func:`add_transition`, :func:`add_linear`, :func:`add_derived`,
called by :mod:`mm_estimator.core.kinds`), which gives
each its code.  The kernels (:mod:`mm_estimator.core.ekf_kernel`, :mod:`mm_estimator.core.kernel`)
call :func:`transition`, :func:`linear` and :func:`derived` with the code and the address of the function's compiled C entry: numba cannot call
an arbitrary Python function, so a registered function gets a ``cfunc`` entry taking pointers
(made on first use and cached beside this module like every kernel), and the compiled kernel calls
it through its address (an indirect call, :func:`_call_transition`).  The addresses travel in the
int tables the bank packs (they change from process to process, so no compiled code holds one).
An unknown code (address 0) returns :data:`~mm_estimator.core.kernel.UNKNOWN_KIND` (a transition)
or NaN (a derived quantity; the update is then NOT_FINITE): never another kind's function.  An
exception in a kind's function (an index out of bounds under ``NUMBA_BOUNDSCHECK=1``) cannot leave
its C entry: the transition returns NOT_FINITE, the derived quantity NaN.

With ``NUMBA_DISABLE_JIT=1`` the same calls run the registered Python functions by code.

Signatures (every array C-contiguous):

* transition: ``fq(x (n), T, ints (ni), reals (nr), f (n), F (n, n), Q (n, n), s1 (n, n), s2 (n, n))``
  writes f(x, T), F = ∂f/∂x and Q (s1, s2 scratch); ``ints``/``reals`` the kind's packed parameters,
  their lengths those of the arrays;
* derived: ``q(x (n), k, a, b, g (n)) -> float``: q(x), and ∇q(x) into g (g is zeroed before);
* linear: ``fq(T, ints (ni), reals (nr), F (n, n), Q (n, n))`` writes a linear kind's F(T) and Q(T)
  (F, Q may be views of wider rows: index them, do not assume contiguity).
"""

from __future__ import annotations

import hashlib
import math
import types as pytypes
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from llvmlite import ir
from numba import carray, cfunc, config, types
from numba.extending import intrinsic, overload

from mm_estimator.core.status import NOT_FINITE, UNKNOWN_KIND

_F64P = types.CPointer(types.float64)  # type: ignore[no-untyped-call]
_I64P = types.CPointer(types.int64)  # type: ignore[no-untyped-call]
_TRANSITION_SIG = types.int64(
    types.int64, types.float64, _I64P, types.int64, _F64P, types.int64,
    _F64P, _F64P, _F64P, _F64P, _F64P, _F64P,
)  # fmt: skip
_DERIVED_SIG = types.float64(types.int64, _F64P, types.int64, types.float64, types.float64, _F64P)
_LINEAR_SIG = types.int64(
    types.int64, types.float64, _I64P, types.int64, _F64P, types.int64,
    _F64P, types.int64, _F64P, types.int64,
)  # fmt: skip


def _transition_entry(n, T, ip, ni, rp, nr, x, f, F, Q, s1, s2):  # type: ignore[no-untyped-def]  # noqa: ANN001, ANN202
    try:  # an exception (an index out of bounds under NUMBA_BOUNDSCHECK) cannot leave a cfunc: a status
        fn(carray(x, n), T, carray(ip, ni), carray(rp, nr), carray(f, n), carray(F, (n, n)),  # type: ignore[name-defined]  # noqa: F821
           carray(Q, (n, n)), carray(s1, (n, n)), carray(s2, (n, n)))  # fmt: skip
    except Exception:  # noqa: BLE001
        return 1
    return 0


def _derived_entry(n, x, k, a, b, g):  # type: ignore[no-untyped-def]  # noqa: ANN001, ANN202
    try:
        return fn(carray(x, n), k, a, b, carray(g, n))  # type: ignore[name-defined]  # noqa: F821
    except Exception:  # noqa: BLE001
        return math.nan


def _linear_entry(n, T, ip, ni, rp, nr, F, ldf, Q, ldq):  # type: ignore[no-untyped-def]  # noqa: ANN001, ANN202
    try:  # F, Q: the first n columns of rows ldf (ldq) doubles apart
        Fv, Qv = carray(F, (n, ldf))[:, :n], carray(Q, (n, ldq))[:, :n]
        fn(T, carray(ip, ni), carray(rp, nr), Fv, Qv)  # type: ignore[name-defined]  # noqa: F821
    except Exception:  # noqa: BLE001
        return 1
    return 0


@dataclass
class Compiled:
    """A registered compiled function: its code, the function, and (on first use) its C entry's address."""

    code: int
    name: str
    fn: Any
    template: Callable[..., Any]
    signature: Any
    _address: int = field(default=0, repr=False)

    @property
    def address(self) -> int:
        """The C entry's address (0 with NUMBA_DISABLE_JIT: the calls go by code)."""
        if self._address == 0 and not config.DISABLE_JIT:  # type: ignore[attr-defined]
            self._address = int(_entry(self).address)
        return self._address


def _entry(c: Compiled) -> Any:
    """The cfunc of ``c``: the template's code with the function as its global ``fn``, named after the
    function and a hash of its byte code (the cache keys an entry by its name)."""
    code = c.fn.py_func.__code__
    digest = hashlib.sha256(code.co_code + repr(code.co_consts).encode()).hexdigest()[:12]
    name = f'entry_{c.name}_{digest}'
    fn = pytypes.FunctionType(
        c.template.__code__, {'fn': c.fn, 'carray': carray, 'math': math}, name
    )
    fn.__qualname__ = name
    fn.__module__ = __name__
    return cfunc(c.signature, cache=True)(fn)


_TRANSITIONS: list[Compiled] = []
_DERIVED: list[Compiled] = []
_LINEAR: list[Compiled] = []


def add_transition(name: str, fn: Any) -> Compiled:
    """Register a compiled transition (signature in the module docstring); returns it with its code."""
    c = Compiled(len(_TRANSITIONS), name, fn, _transition_entry, _TRANSITION_SIG)
    _TRANSITIONS.append(c)
    return c


def add_derived(name: str, fn: Any) -> Compiled:
    """Register a compiled derived quantity (signature in the module docstring); returns it with its code."""
    c = Compiled(len(_DERIVED), name, fn, _derived_entry, _DERIVED_SIG)
    _DERIVED.append(c)
    return c


def add_linear(name: str, fn: Any) -> Compiled:
    """Register a linear kind's compiled ``fq(T, ints, reals, F, Q)`` (module docstring); returns it with
    its code."""
    c = Compiled(len(_LINEAR), name, fn, _linear_entry, _LINEAR_SIG)
    _LINEAR.append(c)
    return c


def _table(c: Compiled) -> list[Compiled]:
    if c.template is _transition_entry:
        return _TRANSITIONS
    return _LINEAR if c.template is _linear_entry else _DERIVED


def remove(c: Compiled) -> None:
    """Forget a registered function (its code then is unknown to the kernels: an error status)."""
    table = _table(c)
    if 0 <= c.code < len(table) and table[c.code] is c:
        table[c.code] = Compiled(c.code, '', None, c.template, c.signature)


def transition(
    code: int,
    address: int,
    x: np.ndarray,
    T: float,
    ints: np.ndarray,
    reals: np.ndarray,
    f: np.ndarray,
    F: np.ndarray,
    Q: np.ndarray,
    s1: np.ndarray,
    s2: np.ndarray,
) -> int:
    """The transition of kind ``code`` (compiled: through ``address``) into f, F, Q; 0, or UNKNOWN_KIND."""
    c = _TRANSITIONS[code] if 0 <= code < len(_TRANSITIONS) else None
    if c is None or c.fn is None:
        return UNKNOWN_KIND
    c.fn(x, T, ints, reals, f, F, Q, s1, s2)
    return 0


def derived(
    code: int, address: int, x: np.ndarray, k: int, a: float, b: float, g: np.ndarray
) -> float:
    """q(x) of derived quantity ``code`` (compiled: through ``address``), ∇q(x) into g; NaN if unknown."""
    c = _DERIVED[code] if 0 <= code < len(_DERIVED) else None
    if c is None or c.fn is None:
        return math.nan
    return float(c.fn(x, k, a, b, g))


def linear(
    code: int,
    address: int,
    n: int,
    T: float,
    ints: np.ndarray,
    io: int,
    ni: int,
    reals: np.ndarray,
    ro: int,
    nr: int,
    F: np.ndarray,
    Q: np.ndarray,
) -> int:
    """F(T), Q(T) (n x n, into F[:n, :n], Q[:n, :n]: rows of unit column stride) of linear kind ``code``
    (compiled: through ``address``) with its packed ints[io : io + ni] and reals[ro : ro + nr] (offsets:
    no views); 0, NOT_FINITE (it raised) or UNKNOWN_KIND."""
    c = _LINEAR[code] if 0 <= code < len(_LINEAR) else None
    if c is None or c.fn is None:
        return UNKNOWN_KIND
    c.fn(T, ints[io : io + ni], reals[ro : ro + nr], F[:n, :n], Q[:n, :n])
    return 0


def _data(context: Any, builder: Any, ty: Any, value: Any) -> tuple[Any, Any]:
    a = context.make_array(ty)(context, builder, value)
    return a.data, builder.extract_value(a.shape, 0)


@intrinsic
def _call_transition(typingctx, address, x, T, ints, reals, f, F, Q, s1, s2):  # type: ignore[no-untyped-def]  # noqa: ANN001, ANN202
    sig = types.int64(address, x, T, ints, reals, f, F, Q, s1, s2)

    def codegen(context, builder, signature, args):  # type: ignore[no-untyped-def]  # noqa: ANN001, ANN202
        ty = signature.args
        xp, n = _data(context, builder, ty[1], args[1])
        ip, ni = _data(context, builder, ty[3], args[3])
        rp, nr = _data(context, builder, ty[4], args[4])
        rest = [_data(context, builder, ty[i], args[i])[0] for i in range(5, 10)]
        i64, f64 = ir.IntType(64), ir.DoubleType()
        dp, lp = f64.as_pointer(), i64.as_pointer()
        fnty = ir.FunctionType(i64, [i64, f64, lp, i64, dp, i64, dp, dp, dp, dp, dp, dp])
        fp = builder.inttoptr(args[0], fnty.as_pointer())
        return builder.call(fp, [n, args[2], ip, ni, rp, nr, xp, *rest])

    return sig, codegen


@intrinsic
def _call_derived(typingctx, address, x, k, a, b, g):  # type: ignore[no-untyped-def]  # noqa: ANN001, ANN202
    sig = types.float64(address, x, k, a, b, g)

    def codegen(context, builder, signature, args):  # type: ignore[no-untyped-def]  # noqa: ANN001, ANN202
        ty = signature.args
        xp, n = _data(context, builder, ty[1], args[1])
        gp, _ = _data(context, builder, ty[5], args[5])
        i64, f64 = ir.IntType(64), ir.DoubleType()
        fnty = ir.FunctionType(f64, [i64, f64.as_pointer(), i64, f64, f64, f64.as_pointer()])
        fp = builder.inttoptr(args[0], fnty.as_pointer())
        return builder.call(fp, [n, xp, args[2], args[3], args[4], gp])

    return sig, codegen


@intrinsic
def _call_linear(typingctx, address, n, T, ints, io, ni, reals, ro, nr, F, Q):  # type: ignore[no-untyped-def]  # noqa: ANN001, ANN202
    sig = types.int64(address, n, T, ints, io, ni, reals, ro, nr, F, Q)

    def codegen(context, builder, signature, args):  # type: ignore[no-untyped-def]  # noqa: ANN001, ANN202
        ty = signature.args
        i64, f64 = ir.IntType(64), ir.DoubleType()
        ip = builder.gep(_data(context, builder, ty[3], args[3])[0], [args[4]])
        rp = builder.gep(_data(context, builder, ty[6], args[6])[0], [args[7]])
        mats = []
        for i in (9, 10):  # the data pointer and the row stride in doubles
            a = context.make_array(ty[i])(context, builder, args[i])
            mats += [
                a.data,
                builder.sdiv(builder.extract_value(a.strides, 0), ir.Constant(i64, 8)),
            ]
        dp, lp = f64.as_pointer(), i64.as_pointer()
        fnty = ir.FunctionType(i64, [i64, f64, lp, i64, dp, i64, dp, i64, dp, i64])
        fp = builder.inttoptr(args[0], fnty.as_pointer())
        return builder.call(fp, [args[1], args[2], ip, args[5], rp, args[8], *mats])

    return sig, codegen


@overload(linear, jit_options={'cache': True})  # type: ignore[typeddict-unknown-key]
def _linear_jit(code, address, n, T, ints, io, ni, reals, ro, nr, F, Q):  # type: ignore[no-untyped-def]  # noqa: ANN001, ANN202
    def impl(code, address, n, T, ints, io, ni, reals, ro, nr, F, Q):  # type: ignore[no-untyped-def]  # noqa: ANN001, ANN202
        if address == 0 or F.strides[1] != 8 or Q.strides[1] != 8:
            return UNKNOWN_KIND
        if _call_linear(address, n, T, ints, io, ni, reals, ro, nr, F, Q) != 0:  # type: ignore[call-arg]
            return NOT_FINITE
        return 0

    return impl


@overload(transition, jit_options={'cache': True})  # type: ignore[typeddict-unknown-key]
def _transition_jit(code, address, x, T, ints, reals, f, F, Q, s1, s2):  # type: ignore[no-untyped-def]  # noqa: ANN001, ANN202
    def impl(code, address, x, T, ints, reals, f, F, Q, s1, s2):  # type: ignore[no-untyped-def]  # noqa: ANN001, ANN202
        if address == 0:
            return UNKNOWN_KIND
        if _call_transition(address, x, T, ints, reals, f, F, Q, s1, s2) != 0:  # type: ignore[call-arg]
            return NOT_FINITE
        return 0

    return impl


@overload(derived, jit_options={'cache': True})  # type: ignore[typeddict-unknown-key]
def _derived_jit(code, address, x, k, a, b, g):  # type: ignore[no-untyped-def]  # noqa: ANN001, ANN202
    def impl(code, address, x, k, a, b, g):  # type: ignore[no-untyped-def]  # noqa: ANN001, ANN202
        if address == 0:
            return math.nan
        return _call_derived(address, x, k, a, b, g)  # type: ignore[call-arg]

    return impl

"""The EKF members' step compiled with numba (unicycle, constant_turn): the one implementation of it.

Plain loops beside the formulas of :mod:`mm_estimator.core.nonlinear` (its docstring derives them).
A bank of linear models and EKF members (no augmented model) steps in one call of :func:`bank_step`
(:meth:`~mm_estimator.core.member_bank.AugmentedBank.step`): IMM mixing across the unequal state spaces
(angles unwrapped about the target's), every model's predict (the linear ones by
:func:`~mm_estimator.core.kernel.model_fq`) and update (:func:`ekf_update`), whitening, the gate, Bayes
and the floor, the fusion — the formulas of :mod:`mm_estimator.core.kernel`.  The other steps (a state
initialised from the measurement, a bank with augmented models) call
:class:`~mm_estimator.core.nonlinear.EKFMember`'s :func:`ekf_predict` and :func:`ekf_update`; the
models' ``step`` (f, F, Q) and derived quantities call :func:`transition_fq` and :func:`derived_value`.

* predict:      x̂⁻ = f(x̂, T),  P⁻ = F P Fᵀ + Q  (F = ∂f/∂x at x̂, symmetrised; angle states wrapped)
* rows:         h(x) = Σ c_q q(x),  H = Σ c_q ∇q(x)  (q a state or a derived quantity)
* update:       ỹ = z − h(x̂⁻) (angles wrapped to [−π, π)),  S = H P⁻ Hᵀ + R = L Lᵀ,  K = P⁻ Hᵀ S⁻¹,
                x̂ = x̂⁻ + K ỹ,  P = (I − K H) P⁻ (I − K H)ᵀ + K R Kᵀ  (Joseph form, symmetrised)
* likelihood:   log N(ỹ; 0, S) = −½ (m log 2π + log|S| + ỹᵀ S⁻¹ ỹ)

``cache=True`` keeps the machine code beside the module; ``make venv`` compiles it once
(:mod:`mm_estimator.warmup`).  With ``NUMBA_DISABLE_JIT=1``
the same functions run as plain Python.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numba import njit, types
from numba.core import cgutils
from numba.core.imputils import impl_ret_borrowed
from numba.extending import intrinsic, overload
from numba.np.arrayobj import populate_array

from mm_estimator.core import dispatch
from mm_estimator.core.kernel import (
    GATED,
    NOT_FINITE,
    NOT_POSITIVE_DEFINITE,
    UNKNOWN_KIND,
    UPDATED,
    bayes_floor,
    cholesky_inverse,
    gain,
    log_likelihood,
    predict_covariance,
    residual,
    update_mean,
    whiten,
)
from mm_estimator.core.kernel import _fuse as kernel_fuse
from mm_estimator.core.kernel import model_fq as kernel_model_fq
from mm_estimator.core.kernel import unpack as kernel_unpack

# what a term of a measurement row is: a state, or a derived quantity (its code, :mod:`dispatch`)
STATE = -1
TERM_WIDTH = 4
"""A term of a measurement row: (row, STATE or a derived quantity's code, k, its C entry's address)."""


def view2(flat: np.ndarray, o: int, rows: int, cols: int) -> np.ndarray:
    """flat[o : o + rows cols] (1-D, C-contiguous) as a (rows, cols) C-contiguous view.  In compiled code
    the view is made in place (:func:`_view`): reshape's call into numba's C helper costs more than the
    small products the kernels make of their workspaces.  The caller keeps it inside ``flat``."""
    return flat[o : o + rows * cols].reshape((rows, cols))


def view3(flat: np.ndarray, o: int, d0: int, d1: int, d2: int) -> np.ndarray:
    """flat[o : o + d0 d1 d2] as a (d0, d1, d2) C-contiguous view (:func:`view2`)."""
    return flat[o : o + d0 * d1 * d2].reshape((d0, d1, d2))


@intrinsic
def _view(typingctx, flat, o, dims):  # type: ignore[no-untyped-def]  # noqa: ANN001, ANN202
    """The C-contiguous view of flat (1-D, C) from element o with the shape ``dims`` (a tuple of ints):
    its data pointer, shape and strides written, flat's memory shared (borrowed, reference counted)."""
    if not _contiguous(flat):
        return None
    nd = len(dims)
    ret = types.Array(flat.dtype, nd, 'C')
    sig = ret(flat, o, dims)

    def codegen(context, builder, signature, args):  # type: ignore[no-untyped-def]  # noqa: ANN001, ANN202
        src = context.make_array(signature.args[0])(context, builder, args[0])
        off = context.cast(builder, args[1], signature.args[1], types.intp)
        shape = [
            context.cast(
                builder, builder.extract_value(args[2], i), signature.args[2][i], types.intp
            )
            for i in range(nd)
        ]
        item = context.get_abi_sizeof(context.get_data_type(signature.args[0].dtype))
        itemsize = context.get_constant(types.intp, item)
        strides = [itemsize] * nd
        for i in range(nd - 2, -1, -1):
            strides[i] = builder.mul(strides[i + 1], shape[i + 1])
        out = context.make_array(ret)(context, builder)
        pack = cgutils.pack_array
        populate_array(  # type: ignore[no-untyped-call]
            out,
            data=builder.gep(src.data, [off]),
            shape=pack(builder, shape),  # type: ignore[no-untyped-call]
            strides=pack(builder, strides),  # type: ignore[no-untyped-call]
            itemsize=itemsize,
            meminfo=src.meminfo,
            parent=None,
        )
        return impl_ret_borrowed(context, builder, ret, out._getvalue())  # type: ignore[no-untyped-call]

    return sig, codegen


def _contiguous(flat: Any) -> bool:
    return isinstance(flat, types.Array) and flat.ndim == 1 and flat.layout == 'C'


@overload(view2, jit_options={'cache': True})  # type: ignore[typeddict-unknown-key]
def _view2_jit(flat, o, rows, cols):  # type: ignore[no-untyped-def]  # noqa: ANN001, ANN202
    if not _contiguous(flat):  # a strided array: reshape's (numba refuses it: no wrong view)
        return lambda flat, o, rows, cols: flat[o : o + rows * cols].reshape((rows, cols))

    def impl(flat, o, rows, cols):  # type: ignore[no-untyped-def]  # noqa: ANN001, ANN202
        _inside(flat, o, rows * cols)
        return _view(flat, o, (rows, cols))  # type: ignore[call-arg]

    return impl


@overload(view3, jit_options={'cache': True})  # type: ignore[typeddict-unknown-key]
def _view3_jit(flat, o, d0, d1, d2):  # type: ignore[no-untyped-def]  # noqa: ANN001, ANN202
    if not _contiguous(flat):
        return lambda flat, o, d0, d1, d2: flat[o : o + d0 * d1 * d2].reshape((d0, d1, d2))

    def impl(flat, o, d0, d1, d2):  # type: ignore[no-untyped-def]  # noqa: ANN001, ANN202
        _inside(flat, o, d0 * d1 * d2)
        return _view(flat, o, (d0, d1, d2))  # type: ignore[call-arg]

    return impl


@njit(cache=True, inline='always')
def _inside(flat: np.ndarray, o: int, size: int) -> None:
    """The in-place view's bounds (the intrinsic writes a pointer and a shape, and checks nothing):
    0 ≤ o and o + size ≤ len(flat), else IndexError, as a slice past the end would be caught by
    NUMBA_BOUNDSCHECK."""
    if o < 0 or size < 0 or o + size > flat.shape[0]:
        raise IndexError('ekf_kernel.view2/view3: the view runs past its workspace')


@njit(cache=True)
def wrap(a: float) -> float:
    """a wrapped to [−π, π)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@njit(cache=True, inline='always')
def nonzeros(A: np.ndarray, nz: np.ndarray, cnt: np.ndarray) -> None:
    """Per row a of A: the columns of its nonzero entries into nz[a, :cnt[a]], in increasing order.  A
    product that skips A's zeros adds exactly the terms the dense product adds other than ±0 (the
    operands finite), in the same order: the same numbers, at the cost of the nonzeros only."""
    for a in range(A.shape[0]):
        c = 0
        for e in range(A.shape[1]):
            if A[a, e] != 0.0:
                nz[a, c] = e
                c += 1
        cnt[a] = c


@njit(cache=True, inline='always')
def sandwich(
    F: np.ndarray, P: np.ndarray, nz: np.ndarray, cnt: np.ndarray, FP: np.ndarray, out: np.ndarray
) -> None:
    """out = F P Fᵀ (+ out's values: the caller puts Q, or 0, in it) over F's nonzeros (:func:`nonzeros`,
    ``nz``, ``cnt``); FP scratch.  As sums of scaled rows, so that the inner loops run along contiguous
    rows with no chain of dependent additions: FP[b, :] = Σ_e F[b, e] P[e, :] (FP = F P), FP transposed
    in place (FP = Pᵀ Fᵀ), then out[a, :] += Σ_e F[a, e] FP[e, :] (F Pᵀ Fᵀ: F P Fᵀ for the symmetric P
    the callers give)."""
    d = P.shape[0]
    for b in range(d):
        for c in range(d):
            FP[b, c] = 0.0
        for i in range(cnt[b]):
            e = nz[b, i]
            fe = F[b, e]
            for c in range(d):
                FP[b, c] += fe * P[e, c]
    for b in range(d):
        for c in range(b):
            v = FP[b, c]
            FP[b, c] = FP[c, b]
            FP[c, b] = v
    for a in range(d):
        for i in range(cnt[a]):
            e = nz[a, i]
            fe = F[a, e]
            for c in range(d):
                out[a, c] += fe * FP[e, c]


@njit(cache=True)
def ekf_predict(
    kind: np.ndarray,
    ints: np.ndarray,
    reals: np.ndarray,
    angles: np.ndarray,
    x: np.ndarray,
    P: np.ndarray,
    T: float,
) -> int:
    """x̂⁻ = f(x̂, T), P⁻ = F P Fᵀ + Q (symmetrised), in place; the ``angles`` slots wrapped to [−π, π).
    ``kind`` = (code, address) of the kind's transition (:func:`mm_estimator.core.dispatch.transition`),
    ``ints``, ``reals`` its packed parameters.  Returns UPDATED, or UNKNOWN_KIND (the kind is not
    registered) or NOT_FINITE (its transition failed), nothing changed."""
    n = x.shape[0]
    fw = np.empty(predict_floats(n))
    iw = np.empty(predict_ints(n), np.int64)
    return predict_in(kind, ints, reals, angles, x, P, T, fw, iw)


@njit(cache=True, inline='always')
def predict_floats(n: int) -> int:
    """The doubles :func:`predict_in` uses of its float workspace (n states)."""
    return n + 4 * n * n


@njit(cache=True, inline='always')
def predict_ints(n: int) -> int:
    """The integers :func:`predict_in` uses of its int workspace (n states)."""
    return n * n + n


@njit(cache=True)
def predict_in(
    kind: np.ndarray,
    ints: np.ndarray,
    reals: np.ndarray,
    angles: np.ndarray,
    x: np.ndarray,
    P: np.ndarray,
    T: float,
    fw: np.ndarray,
    iw: np.ndarray,
) -> int:
    """:func:`ekf_predict` with its scratch taken from the workspaces fw (≥ :func:`predict_floats`) and
    iw (≥ :func:`predict_ints`): no allocation."""
    n = x.shape[0]
    nn = n * n
    f = fw[:n]
    F = view2(fw, n, n, n)
    Q = view2(fw, n + nn, n, n)
    s1 = view2(fw, n + 2 * nn, n, n)
    s2 = view2(fw, n + 3 * nn, n, n)
    status = dispatch.transition(kind[0], kind[1], x, T, ints, reals, f, F, Q, s1, s2)
    if status != 0:
        return status
    # P⁻ = F P Fᵀ + Q over F's nonzeros (a transition's Jacobian is mostly zeros), symmetrised
    nz = view2(iw, 0, n, n)
    cnt = iw[nn : nn + n]
    nonzeros(F, nz, cnt)
    sandwich(F, P, nz, cnt, s1, Q)  # Q += F P Fᵀ (Q is this step's scratch)
    for a in range(n):
        for b in range(a, n):
            v = 0.5 * (Q[a, b] + Q[b, a])
            P[a, b] = v
            P[b, a] = v
    for a in range(n):
        x[a] = f[a]
    for i in angles:
        x[i] = wrap(x[i])
    return UPDATED


@njit(cache=True)
def rows_evaluate(
    x: np.ndarray, terms: np.ndarray, coefs: np.ndarray, h: np.ndarray, H: np.ndarray
) -> None:
    """h(x) = Σ c_q q(x) per row and H = Σ c_q ∇q(x) into h (m) and H (m x n).  Term t: ``terms[t]`` =
    (row, code, k, address) with code STATE (q = x_k) or a derived quantity's
    (:func:`mm_estimator.core.dispatch.derived`: NaN for an unknown one), ``coefs[t]`` = (c, a, b)."""
    rows_in(x, terms, coefs, h, H, np.empty(x.shape[0]))


@njit(cache=True, inline='always')
def rows_in(
    x: np.ndarray, terms: np.ndarray, coefs: np.ndarray, h: np.ndarray, H: np.ndarray,
    g: np.ndarray,
) -> None:  # fmt: skip
    """:func:`rows_evaluate` with the gradient's scratch g (n) the caller's: no allocation."""
    n = x.shape[0]
    for r in range(h.shape[0]):
        h[r] = 0.0
        for i in range(n):
            H[r, i] = 0.0
    for t in range(terms.shape[0]):
        r, code, k = terms[t, 0], terms[t, 1], terms[t, 2]
        c = coefs[t, 0]
        if code == STATE:
            h[r] += c * x[k]
            H[r, k] += c
        else:
            for i in range(n):
                g[i] = 0.0
            value = dispatch.derived(code, terms[t, 3], x, k, coefs[t, 1], coefs[t, 2], g)
            h[r] += c * value
            for i in range(n):
                H[r, i] += c * g[i]


@njit(cache=True)
def moments(
    x: np.ndarray,
    P: np.ndarray,
    terms: np.ndarray,
    coefs: np.ndarray,
    mean: np.ndarray,
    cov: np.ndarray,
) -> None:
    """Mean h(x) and covariance H P Hᵀ of the rows (:func:`rows_evaluate`) into mean (k) and cov (k x k): the
    linearised moments of the quantities a fusion asks of a member (a row without terms: 0, variance 0).
    Rows of states only (h_r = Σ_t c_t x_{k_t}, the usual fused rows): mean_r = Σ_t c_t x_{k_t} and
    cov_rq = Σ_{t ∈ r} Σ_{u ∈ q} c_t c_u P[k_t, k_u] over the terms, without forming H."""
    n, k = x.shape[0], mean.shape[0]
    states = True
    single = (
        terms.shape[0] == k
    )  # row r is the one term r (the fused states): cov_rq = c_r c_q P[k_r, k_q]
    for t in range(terms.shape[0]):
        if terms[t, 1] != STATE:
            states = False
        if terms[t, 0] != t:
            single = False
    if states and single:
        for r in range(k):
            a, c = terms[r, 2], coefs[r, 0]
            mean[r] = c * x[a]
            for q in range(k):
                cov[r, q] = c * coefs[q, 0] * P[a, terms[q, 2]]
        return
    if states:
        for r in range(k):
            mean[r] = 0.0
            for q in range(k):
                cov[r, q] = 0.0
        for t in range(terms.shape[0]):
            r, a, c = terms[t, 0], terms[t, 2], coefs[t, 0]
            mean[r] += c * x[a]
            for u in range(terms.shape[0]):
                cov[r, terms[u, 0]] += c * coefs[u, 0] * P[a, terms[u, 2]]
        return
    H = np.empty((k, n))
    rows_evaluate(x, terms, coefs, mean, H)
    nz = np.empty((k, n), np.int64)  # H's nonzeros (a row measuring a state has one)
    cnt = np.empty(k, np.int64)
    nonzeros(H, nz, cnt)
    HP = np.empty((k, n))
    for r in range(k):
        for b in range(n):
            acc = 0.0
            for i in range(cnt[r]):
                a = nz[r, i]
                acc += H[r, a] * P[a, b]
            HP[r, b] = acc
    for r in range(k):
        for q in range(k):
            acc = 0.0
            for i in range(cnt[q]):
                b = nz[q, i]
                acc += HP[r, b] * H[q, b]
            cov[r, q] = acc


@njit(cache=True)
def ekf_update(
    x: np.ndarray,
    P: np.ndarray,
    angles: np.ndarray,
    terms: np.ndarray,
    coefs: np.ndarray,
    z: np.ndarray,
    R: np.ndarray,
    angle: np.ndarray,
    y: np.ndarray,
    S: np.ndarray,
    w: np.ndarray,
) -> tuple[int, float, float]:
    """The EKF update (module docstring) of x (n), P (n x n) in place with z (m), R (m x m), the rows
    (:func:`rows_evaluate`); ``angle`` (m) marks wrapped components, ``angles`` the angle states (wrapped
    after).  ỹ into y, S (symmetrised) into S, L⁻¹ ỹ into w.  Returns (UPDATED, log N(ỹ; 0, S),
    ỹᵀ S⁻¹ ỹ), or (NOT_POSITIVE_DEFINITE or NOT_FINITE, NaN, NaN) with x and P unchanged."""
    n, m = x.shape[0], z.shape[0]
    fw = np.empty(update_floats(n, m))
    iw = np.empty(update_ints(n, m), np.int64)
    return update_in(x, P, angles, terms, coefs, z, R, angle, y, S, w, fw, iw)


@njit(cache=True, inline='always')
def update_floats(n: int, m: int) -> int:
    """The doubles :func:`update_in` uses of its float workspace (n states, m rows)."""
    return n * n + 7 * n * m + 2 * m * m + m + 3 * n


@njit(cache=True, inline='always')
def update_ints(n: int, m: int) -> int:
    """The integers :func:`update_in` uses of its int workspace (n states, m rows)."""
    return m * n + m


@njit(cache=True)
def update_in(
    x: np.ndarray,
    P: np.ndarray,
    angles: np.ndarray,
    terms: np.ndarray,
    coefs: np.ndarray,
    z: np.ndarray,
    R: np.ndarray,
    angle: np.ndarray,
    y: np.ndarray,
    S: np.ndarray,
    w: np.ndarray,
    fw: np.ndarray,
    iw: np.ndarray,
) -> tuple[int, float, float]:
    """:func:`ekf_update` with its scratch taken from the workspaces fw (≥ :func:`update_floats`) and iw
    (≥ :func:`update_ints`): no allocation."""
    n, m = x.shape[0], z.shape[0]
    h = fw[:m]
    H = view2(fw, m, m, n)
    rows_in(x, terms, coefs, h, H, fw[m + m * n : m + m * n + n])
    for r in range(m):
        y[r] = residual(z[r], h[r], angle[r])
    hz = view2(iw, 0, m, n)  # H's nonzeros (a row measuring a state has one)
    hc = iw[m * n : m * n + m]
    nonzeros(H, hz, hc)
    o = m + m * n + n
    PHt = view2(fw, o, n, m)  # P⁻ Hᵀ over H's nonzeros
    for a in range(n):
        for r in range(m):
            acc = 0.0
            for i in range(hc[r]):
                b = hz[r, i]
                acc += P[a, b] * H[r, b]
            PHt[a, r] = acc
    for r in range(m):
        for q in range(m):
            acc = R[r, q]
            for i in range(hc[r]):
                a = hz[r, i]
                acc += H[r, a] * PHt[a, q]
            S[r, q] = acc
    for r in range(m):
        for q in range(r):
            v = 0.5 * (S[r, q] + S[q, r])
            S[r, q] = v
            S[q, r] = v
    # S = L Lᵀ, ỹᵀ S⁻¹ ỹ = |L⁻¹ ỹ|², K = P⁻ Hᵀ S⁻¹, x̂ = x̂⁻ + K ỹ, the Joseph form (kernel's, shared)
    o += n * m
    L = view2(fw, o, m, m)
    o += m * m
    Linv = view2(fw, o, m, m)
    log_det = cholesky_inverse(S, Linv, L)
    if math.isnan(log_det):
        return NOT_POSITIVE_DEFINITE, math.nan, math.nan
    nis = whiten(Linv, y, 0, w, 0, m)
    o += m * m
    K = view2(fw, o, n, m)
    gain(PHt, Linv, L, K, n, m)  # S⁻¹ into L (no longer needed)
    o += n * m
    X = view2(fw, o, 1, n)
    update_mean(x, K, y, 0, X, 0, n, m)
    xn = X[0]
    o += n
    # The Joseph form P = T P⁻ Tᵀ + K R Kᵀ, T = I − K H, as U = T P⁻ = P⁻ − K B (B = (P⁻ Hᵀ)ᵀ = H P⁻, P⁻
    # symmetric), then U Tᵀ + K R Kᵀ = U + W Kᵀ with W = K R − U Hᵀ (U Hᵀ over H's nonzeros, U's entries
    # formed there only): the same matrix, in one pass over P, P[a, :] = P⁻[a, :] − Σ_r A[a, r] C[r, :]
    # with A = [K, −W] (n x 2m) and C = [B; Kᵀ] (2m x n) (rows contiguous, the products in the order of
    # U's, then W Kᵀ's)
    m2 = 2 * m
    A = view2(fw, o, n, m2)
    o += n * m2
    C = view2(fw, o, m2, n)
    o += m2 * n
    Pn = view2(fw, o, n, n)
    for r in range(m):
        for c in range(n):
            C[r, c] = PHt[c, r]
            C[m + r, c] = K[c, r]
    for a in range(n):
        for r in range(m):
            A[a, r] = K[a, r]
        for r in range(m):
            acc = 0.0
            for q in range(m):
                acc += K[a, q] * R[q, r]
            for i in range(hc[r]):
                c = hz[r, i]
                u = P[a, c]
                for q in range(m):
                    u -= K[a, q] * C[q, c]
                acc -= u * H[r, c]
            A[a, m + r] = -acc
    # a NaN or Inf anywhere makes a sum non-finite: the column sums (independent, vectorised) of Pn
    # and x̂ in fin, then their sum
    fin = fw[o + n * n : o + n * n + n]
    for c in range(n):
        fin[c] = xn[c]
    for a in range(n):
        for c in range(n):
            Pn[a, c] = P[a, c]
        for r in range(m2):
            v = A[a, r]
            for c in range(n):
                Pn[a, c] -= v * C[r, c]
        for c in range(n):
            fin[c] += Pn[a, c]
    total = 0.0
    for c in range(n):
        total += fin[c]
    ll = log_likelihood(log_det, nis, m)
    if not (math.isfinite(total) and math.isfinite(ll)):
        return NOT_FINITE, math.nan, math.nan
    for a in range(n):
        x[a] = xn[a]
        for b in range(a, n):  # ½ (Pn + Pnᵀ), one triangle (the sum is symmetric)
            v = 0.5 * (Pn[a, b] + Pn[b, a])
            P[a, b] = v
            P[b, a] = v
    for i in angles:
        x[i] = wrap(x[i])
    return UPDATED, ll, nis


@njit(cache=True)
def whiten_stack(y: np.ndarray, S: np.ndarray, w: np.ndarray, nis: np.ndarray) -> bool:
    """w_j = L_j⁻¹ ỹ_j with S_j = L_j L_jᵀ (lower Cholesky) and nis_j = |w_j|² = ỹ_jᵀ S_j⁻¹ ỹ_j, for y (J, m),
    S (J, m, m) into w (J, m), nis (J); False when some S_j is not positive definite or a value not finite."""
    J, m = y.shape
    L = np.empty((m, m))
    Linv = np.empty((m, m))
    for j in range(J):
        if math.isnan(cholesky_inverse(S[j], Linv, L)):
            return False
        nis[j] = whiten(Linv, y[j], 0, w[j], 0, m)
    for j in range(J):
        if not math.isfinite(nis[j]):
            return False
    return True


# ----------------------------------------------------------------------------- a bank step in one call


@njit(cache=True)
def _mix_target(
    j: int,
    prob: np.ndarray,
    M: np.ndarray,
    X: np.ndarray,
    P: np.ndarray,
    local: np.ndarray,
    unwrap: np.ndarray,
    x0: np.ndarray,
    P0: np.ndarray,
    xs: np.ndarray,
) -> float:
    """The IMM interaction for target j into x0 (n), P0 (n x n) (union space, zero outside j's states);
    returns c̄_j = Σ_i M_ij μ_i.  As :func:`mm_estimator.core.kernel.imm_mix` (x̂^{i→j}: source i's
    estimate of the states both have, target j's own on the states only j has, cross-covariance zero),
    with the ``unwrap`` states (angles) of the sources taken as x̂^j + wrap(x̂^i − x̂^j)."""
    J, n = X.shape
    c = 0.0
    for i in range(J):
        c += M[i * J + j] * prob[i]
    div = c if c > 0.0 else 1.0
    for a in range(n):
        x0[a] = 0.0
        for b in range(n):
            P0[a, b] = 0.0
    for sweep in range(2):  # 0: x̂^{0j} = Σ_i μ_{i|j} x̂^{i→j};  1: P^{0j}
        for i in range(J):
            mu = M[i * J + j] * prob[i] / div
            for a in range(n):
                if local[j * n + a] < 0:
                    continue
                if local[i * n + a] >= 0:
                    v = X[i, a]
                    for u in unwrap:
                        if u == a:
                            v = X[j, a] + wrap(X[i, a] - X[j, a])
                else:
                    v = X[j, a]
                xs[a] = v
            if sweep == 0:
                for a in range(n):
                    if local[j * n + a] >= 0:
                        x0[a] += mu * xs[a]
                continue
            for a in range(n):
                if local[j * n + a] < 0:
                    continue
                ia = local[i * n + a] >= 0
                da = xs[a] - x0[a]
                for b in range(n):
                    if local[j * n + b] < 0:
                        continue
                    ib = local[i * n + b] >= 0
                    if ia and ib:
                        pab = P[i, a, b]
                    elif not ia and not ib:
                        pab = P[j, a, b]
                    else:
                        pab = 0.0
                    P0[a, b] += mu * (pab + da * (xs[b] - x0[b]))
    return c


@njit(cache=True)
def bank_step(
    LX: np.ndarray,
    LP: np.ndarray,
    lints: np.ndarray,
    lreals: np.ndarray,
    EX: np.ndarray,
    EP: np.ndarray,
    ekind: np.ndarray,
    eints: np.ndarray,
    epar: np.ndarray,
    eang: np.ndarray,
    which: np.ndarray,
    dims: np.ndarray,
    uslots: np.ndarray,
    local: np.ndarray,
    terms: np.ndarray,
    coefs: np.ndarray,
    count: np.ndarray,
    fterms: np.ndarray,
    fcoefs: np.ndarray,
    fcount: np.ndarray,
    unwrap: np.ndarray,
    fangles: np.ndarray,
    prob: np.ndarray,
    M: np.ndarray,
    floor: float,
    mix: bool,
    z: np.ndarray,
    R: np.ndarray,
    angle: np.ndarray,
    dt: float,
    gate: float,
    out: np.ndarray,
    scale: np.ndarray,
) -> int:
    """One measurement for a bank of linear models (the inner FilterBank's LX (J_l, n + 1), LP, its packed
    tables ``lints``, ``lreals`` of this dt) and EKF members (EX (K, dmax) their own means, EP (K, dmax²)
    their covariances flat; member k's row ``ekind[k]`` = (code, address, ni, nr, na) gives its kind (as
    :func:`ekf_predict` takes it) and the lengths of its packed parameters eints[k, :ni], epar[k, :nr]
    and of its angle slots eang[k, :na]: nothing is read past them), in one call: IMM mixing (``mix``, :func:`_mix_target`), every model's
    predict and EKF update (:func:`ekf_update`, the linear models' rows are their measured states),
    whitening, the gate, Bayes and the floor, the fusion.  Model j (bank order) is linear (``which[j]`` =
    0) or an EKF member (1), the ``pos``-th of its group by its rank in ``which``; ``dims``, ``uslots``
    (J, dmax) its union slots, ``local`` (J n) flat union state -> own index or −1.  Its rows:
    terms[j, :count[j]], coefs (as :func:`rows_evaluate`); its fused rows fterms, fcoefs, fcount (EKF
    members; a linear model's fused states are the first nf union states).  ``unwrap``: the union angle
    states (mixing), ``fangles``: the fused angles (averaged about the most probable model's).
    ``out`` as kernel.step's: p (J), fused mean (nf), covariance (nf²), ỹ (J m), S (J m²), NIS (J),
    log-likelihood (J), L⁻¹ ỹ (J m).  Model j takes the noise scale[j] R (its measurement-fault
    hypothesis).  Returns UPDATED, GATED, NOT_POSITIVE_DEFINITE, NOT_FINITE or UNKNOWN_KIND (a member's
    kind or a linear model's form unknown); nothing is changed unless UPDATED."""
    J = which.shape[0]
    n = LX.shape[1] - 1
    m = z.shape[0]
    nf = fterms.shape[1]
    dmax = uslots.shape[1]
    _, _, _, lkind, ldims, lslots, _, lpower, ltable, lpar, _ = kernel_unpack(lints, lreals)
    ldmax = lslots.shape[0] // LX.shape[0] if LX.shape[0] > 0 else 1
    # one float and one int workspace for the whole step (no allocation per model): the own-space
    # estimates xo (J, dmax) and covariances Po (J, d_j²) flat, the fused rows' moments Xf, Pf, the linear
    # models' F, Q and scratch, the noise scaled, the members' scratch (:func:`predict_in`, :func:`update_in`)
    dd = dmax * dmax
    mw = max(predict_floats(dmax), update_floats(dmax, m))
    o_po = J * dmax
    o_xf = o_po + J * dd
    o_pf = o_xf + J * nf
    o_lin = o_pf + J * nf * nf
    ll2 = ldmax * ldmax
    o_r = o_lin + 4 * ll2 + ldmax
    o_m = o_r + m * m
    ws = np.empty(o_m + mw)
    xo = view2(ws, 0, J, dmax)
    Po = view2(ws, o_po, J, dd)
    Xf = view2(ws, o_xf, J, nf)
    Pf = view3(ws, o_pf, J, nf, nf)
    F = view2(ws, o_lin, ldmax, ldmax)
    Q = view2(ws, o_lin + ll2, ldmax, ldmax)
    FP = view2(ws, o_lin + 2 * ll2, ldmax, ldmax)
    Pn = view2(ws, o_lin + 3 * ll2, ldmax, ldmax)
    xp = ws[o_lin + 4 * ll2 : o_r]
    Rs = view2(ws, o_r, m, m)
    fw = ws[o_m:]
    iw = np.empty(J + max(predict_ints(dmax), update_ints(dmax, m)), np.int64)
    pos = iw[:J]
    iw = iw[J:]
    # own-space estimates of every model (bank order), their group positions
    nl, ne = 0, 0
    for j in range(J):
        d = dims[j]
        if which[j] == 0:
            pos[j] = nl
            nl += 1
            for a in range(d):
                xo[j, a] = LX[pos[j], uslots[j, a]]
                for b in range(d):
                    Po[j, a * d + b] = LP[pos[j], uslots[j, a], uslots[j, b]]
        else:
            pos[j] = ne
            ne += 1
            for a in range(d):
                xo[j, a] = EX[pos[j], a]
            for a in range(d * d):
                Po[j, a] = EP[pos[j], a]
    prior = prob
    if mix:  # the IMM interaction on the union states
        X = np.zeros((J, n))
        P = np.zeros((J, n, n))
        for j in range(J):
            d = dims[j]
            for a in range(d):
                X[j, uslots[j, a]] = xo[j, a]
                for b in range(d):
                    P[j, uslots[j, a], uslots[j, b]] = Po[j, a * d + b]
        prior = np.empty(J)
        x0 = np.empty(n)
        P0 = np.empty((n, n))
        xs = np.empty(n)
        for j in range(J):
            prior[j] = _mix_target(j, prob, M, X, P, local, unwrap, x0, P0, xs)
            d = dims[j]
            for a in range(d):
                xo[j, a] = x0[uslots[j, a]]
                for b in range(d):
                    Po[j, a * d + b] = 0.5 * (
                        P0[uslots[j, a], uslots[j, b]] + P0[uslots[j, b], uslots[j, a]]
                    )
    o = J + nf + nf * nf
    Y = view2(out, o, J, m)
    o += J * m
    S3 = view3(out, o, J, m, m)
    o += J * m * m
    nis = out[o : o + J]
    o += J
    loglik = out[o : o + J]
    o += J
    W = view2(out, o, J, m)
    noangle = iw[:0]
    for j in range(J):  # each model's predict and update in place in its xo, Po rows (scratch)
        d = dims[j]
        k = pos[j]
        x = xo[j, :d]
        Pj = view2(Po[j], 0, d, d)
        ang = noangle
        if which[j] == 1:
            row = ekind[k]
            ang = eang[k, : row[4]]
            if dt > 0.0:
                status = predict_in(
                    row, eints[k, : row[2]], epar[k, : row[3]], ang, x, Pj, dt, fw, iw
                )
                if status != UPDATED:
                    return status
        elif dt > 0.0:  # x̂⁻ = F x̂, P⁻ = F P Fᵀ + Q
            if not kernel_model_fq(lkind[k], k, d, ldmax, lpower, ltable, lpar, dt, F, Q):
                return UNKNOWN_KIND
            for a in range(d):
                acc = 0.0
                for b in range(d):
                    acc += F[a, b] * x[b]
                xp[a] = acc
            for a in range(d):
                x[a] = xp[a]
            predict_covariance(F[:d, :d], Q[:d, :d], Pj, FP[:d, :d], Pn[:d, :d], False)
        Rj = R
        if scale[j] != 1.0:  # model j's noise: s_j R
            for a in range(m):
                for b in range(m):
                    Rs[a, b] = R[a, b] * scale[j]
            Rj = Rs
        status, ll, v2 = update_in(x, Pj, ang, terms[j, : count[j]], coefs[j, : count[j]], z, Rj,
                                   angle, Y[j], S3[j], W[j], fw, iw)  # fmt: skip
        if status != UPDATED:
            return status
        loglik[j] = ll
        nis[j] = v2
    if gate > 0.0 and nis.min() > gate * gate:
        return GATED
    p_out = out[:J]
    bayes_floor(prior, loglik, floor, p_out)
    # commit, then the fusion
    for j in range(J):
        d = dims[j]
        k = pos[j]
        if which[j] == 0:
            for a in range(n + 1):
                LX[k, a] = 0.0
                for b in range(n + 1):
                    LP[k, a, b] = 0.0
            for a in range(d):
                LX[k, uslots[j, a]] = xo[j, a]
                for b in range(d):
                    LP[k, uslots[j, a], uslots[j, b]] = Po[j, a * d + b]
            for a in range(nf):
                Xf[j, a] = LX[k, a]
                for b in range(nf):
                    Pf[j, a, b] = LP[k, a, b]
        else:
            for a in range(d):
                EX[k, a] = xo[j, a]
            for a in range(d * d):
                EP[k, a] = Po[j, a]
            moments(xo[j, :d], view2(Po[j], 0, d, d), fterms[k, : fcount[k]],
                    fcoefs[k, : fcount[k]], Xf[j], Pf[j])  # fmt: skip
    ref = 0
    for j in range(J):
        if p_out[j] > p_out[ref]:
            ref = j
    for r in fangles:
        for j in range(J):
            Xf[j, r] = Xf[ref, r] + wrap(Xf[j, r] - Xf[ref, r])
    mean = out[J : J + nf]
    cov = out[J + nf : J + nf + nf * nf]
    kernel_fuse(Xf, Pf, p_out, nf, mean, cov)
    for r in fangles:
        mean[r] = wrap(mean[r])
    for a in range(nf):
        for b in range(a):
            v = 0.5 * (cov[a * nf + b] + cov[b * nf + a])
            cov[a * nf + b] = v
            cov[b * nf + a] = v
    return UPDATED

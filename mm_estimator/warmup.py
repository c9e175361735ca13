"""The estimator's compiled kernels, compiled once: ``python -m mm_estimator.warmup`` (``make venv``, the demo,
and after ``colcon build``: ``ros2 run mm_estimator mm_estimator_warmup``).

The kernels are numba functions with ``cache=True``: the first call of a signature compiles it (tens of
seconds for the whole set on a 2-core machine) and writes the machine code into ``__pycache__`` beside the
module (or ``NUMBA_CACHE_DIR``); every later process loads it from there in a fraction of a second.  Each
group below calls its kernels with the types the product calls them with, so a warmed cache holds every
signature the bank, the EKF members, the CDR decoder and the node's raw path use:

* ``linear``: :mod:`mm_estimator.core.kernel` (the linear bank's step and run, predict, fuse, ...);
* ``ekf``: :mod:`mm_estimator.core.ekf_kernel` (EKF members, and the bank step of linear and EKF members);
* ``cdr``: :mod:`mm_estimator.io.cdr` (the CDR decoder);
* ``raw``: :mod:`mm_estimator.io.raw_step` (the node's per-message path: decode, step, encode);
* ``member``: :mod:`mm_estimator.io.member_step` (the node's per-message path of EKF-member banks and
  the vectorised readers' rows).

:func:`cold` tells, before anything is compiled, which groups' caches are missing or stale (numba's cache
index of the group's entry point is absent, of another numba version, or older than its source), so that
whoever waits is told first (:data:`COMPILING`).  This module sits above the core and io in the layers: the
kernels' modules know nothing of their warm-up.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Iterable, Sequence
from typing import Any

import numpy as np

from mm_estimator.core import ekf_kernel as ek
from mm_estimator.core import kernel as k
from mm_estimator.core import member_run
from mm_estimator.core.bank import FilterBank
from mm_estimator.core.kinds import KINDS, build_model
from mm_estimator.core.member_bank import AugmentedBank
from mm_estimator.core.member_run import MemberRun
from mm_estimator.core.model_kinds import constant_turn_model, unicycle_model
from mm_estimator.core.nonlinear import EKFMember, NonlinearModel, member_rows
from mm_estimator.io import cdr, member_step, outputs, raw_step, ros1bag

COMPILE_SECONDS = {'linear': 17, 'ekf': 10, 'cdr': 3, 'raw': 8, 'member': 15}
"""About how long each group takes to compile from an empty cache on a quiet 2-core machine: 38 s for the
four (README, "Compilation"), split as measured here under load (104, 64, 16 and 51 s at a load of 6.5);
the line adds those of the cold groups."""

COMPILING = "compiling the estimator's kernels once, about {seconds} s ({groups})"
"""The one line said before compiling (make venv, the demo, the node when its cache is cold)."""


def warm_linear() -> None:
    """Every function of :mod:`~mm_estimator.core.kernel` with the types the bank calls it with."""
    J, n, m, d = 2, 4, 2, 4
    kind = np.array([k.KINEMATIC, k.TURN], np.int64)
    dims = np.array([4, 4], np.int64)
    slots = np.tile(np.arange(4, dtype=np.int64), (J, 1))
    local = np.tile(np.arange(4, dtype=np.int64), (J, 1))
    power = np.zeros((J, 2, d, d), np.int64)
    table = np.zeros((J, 2, d, d))
    table[:, 0] = np.eye(d)
    par = np.array([[0.0, 0.1], [0.3, 0.1]])
    M = np.full((J, J), 0.5)
    reals = k.pack_reals(0.01, table, par, M)
    x = np.zeros((J, n))
    P = np.tile(np.eye(n), (J, 1, 1))
    prob = np.full(J, 0.5)
    out = np.empty(k.out_size(J, n, m))
    work = np.empty(k.work_shape(J, n, d, m))
    idx = np.array([0, 1], np.int64)
    R = np.eye(m)[None]
    angle = np.zeros(m, np.bool_)
    state = np.empty(k.state_size(J, n, reals.size))
    o = J * n + J * n * n
    state[:o] = np.concatenate((x.ravel(), P.ravel()))
    state[o : o + J] = prob
    state[o + J :] = reals
    for mode in (k.FLOORED, k.IMM):
        ints = k.pack_ints(4, mode, kind, dims, slots, local, power)
        for dt in (-1.0, 0.1):
            k.step(state, ints, idx, np.zeros(m), R, angle, dt, 0.0, out, work, np.ones(J))
            k.step(state, ints, idx, np.zeros(m), R[0], angle, dt, 0.0, out, work, np.ones(J))
        k.run(x, P, prob, ints, reals, idx, np.zeros((3, m)), np.tile(R, (3, 1, 1)), angle,
              np.arange(1, 4, dtype=np.int64), -1, 0.0, np.empty((3, out.size)), work, np.ones(J))  # fmt: skip
        k.run_recorded(x, P, prob, ints, reals, idx, np.zeros((3, m)), np.tile(R, (3, 1, 1)),
                       angle, np.arange(1, 4, dtype=np.int64), -1, 0.0, np.empty((3, out.size)),
                       work, np.ones(J), np.empty((3, J, n)), np.empty((3, J, n, n)))  # fmt: skip
    k.predict(x, P, ints, reals, 0.1)
    k.fuse(x, P, prob, n, np.empty(n), np.empty((n, n)))
    k.cholesky_inverse(np.eye(m), np.empty((m, m)), np.empty((m, m)))
    k.bayes_floor(prob, np.zeros(J), 0.01, np.empty(J))
    k.turn_fq(0.3, 0.1, 0.1, np.empty((4, 4)), np.empty((4, 4)))


def warm_ekf() -> None:
    """Every function of :mod:`~mm_estimator.core.ekf_kernel` with the types the members call it with:
    every registered EKF kind (:data:`mm_estimator.core.kinds.KINDS`, its ``example`` spec) as an
    EKFMember (its transition's C entry, predict, update with a state and a derived row, moments), and
    :func:`~mm_estimator.core.ekf_kernel.bank_step` as AugmentedBank calls it (with and without linear
    models, floored and imm)."""
    for kind in KINDS.ekf_kinds():
        model = kind.build('w', kind.example)
        assert isinstance(model, NonlinearModel)
        f = EKFMember(model)
        f.x[:] = 0.5
        quantities = (model.states[0], *tuple(model.derived)[:1])
        for m in (1, len(quantities)):
            plan = member_rows(model, [((q, 1.0),) for q in quantities[:m]])
            f.predict(0.1)
            f.update(plan, np.zeros(m), np.eye(m), np.zeros(m, np.bool_))
            f.moments(quantities[:m])
    for m in (1, 2):
        ek.whiten_stack(
            np.zeros((3, m)), np.tile(np.eye(m), (3, 1, 1)), np.empty((3, m)), np.empty(3)
        )
    ek.wrap(0.5)
    cv = build_model('cv', 'constant_velocity', {'axes': ('x', 'y'), 'q': 0.1})
    uni = unicycle_model('u', [0.1, 0.1]).with_initial(np.zeros(5), np.eye(5), False)
    turn = constant_turn_model('t', ('x', 'y'), 0.1, 0.01).with_initial(
        np.zeros(5), np.eye(5), False
    )
    cv = cv.with_initial(np.zeros(4), np.eye(4), False)
    M = np.array([[0.9, 0.1], [0.1, 0.9]])
    for models in ((cv, uni), (uni, turn)):
        for mode in ('floored', 'imm'):
            bank = AugmentedBank(models, np.full(2, 0.5), ('x', 'y', 'yaw'), mode, 0.01, M)
            for i, rows in enumerate((['x', 'y'], ['yaw'], ['x', 'y'])):
                z = np.full(len(rows), 0.1)
                bank.step((i + 1) * 10_000_000, bank.measurement_indices(rows), z,
                          np.eye(len(rows)), np.array([r == 'yaw' for r in rows]))  # fmt: skip
                bank.fused()


def warm_cdr() -> None:
    """The CDR decoder (:func:`~mm_estimator.io.cdr.decode`) and the Odometry encoder
    (:func:`~mm_estimator.io.outputs.odometry_kernel`)."""
    cdr.decode('geometry_msgs/msg/PointStamped', [bytes(48)])
    cdr.decode('sensor_msgs/msg/NavSatFix', [bytes(48)])
    # the ROS 1 bags' native reading (io.ros1bag, bagio.stream_batches(native_ros1=True))
    cdr.decode('geometry_msgs/msg/PointStamped', [bytes(48)], ros1=True)
    one, z = np.ones(1, np.int64), np.zeros(1, np.int64)
    cdr.ros1_check(
        np.zeros(48, np.uint8), z, one, one, one, np.zeros(1, np.int64), np.zeros(1, np.bool_)
    )
    ros1bag.records(np.zeros(48, np.uint8), z, np.zeros(1, np.int64), np.zeros(1, np.int64))
    # the Odometry output's encoder (io.outputs.odometry_kernel), the node's and replay's
    outputs.odometry_kernel(
        np.zeros(3), np.eye(3), np.zeros(3), np.zeros(85, np.int64), np.full(3, -1, np.int64), -1,
        np.zeros(0, np.int64), np.empty(85),
    )  # fmt: skip


def warm_raw() -> None:
    """:func:`~mm_estimator.io.raw_step.raw_step` with the types :class:`~mm_estimator.io.raw_step.RawPath`
    calls it with (the message bytes are a read-only buffer, as np.frombuffer of bytes gives)."""
    J, n, m = 2, 4, 2
    kind = np.array([k.KINEMATIC, k.TURN], np.int64)
    slots = local = np.tile(np.arange(n, dtype=np.int64), (J, 1))
    ints = k.pack_ints(n, k.FLOORED, kind, np.full(J, n), slots, local,
                       np.zeros((J, 2, n, n), np.int64))  # fmt: skip
    table = np.zeros((J, 2, n, n))
    table[:, 0] = np.eye(n)
    reals = k.pack_reals(0.01, table, np.array([[0.0, 0.1], [0.3, 0.1]]), np.zeros((J, J)))
    rows, width = k.work_shape(J, n, n, m)
    raw_step.raw_step(
        np.frombuffer(bytes(48), np.uint8), np.zeros(6, np.int64), np.zeros(0, np.int64),
        np.zeros(0, np.int64), np.zeros((1, 3)), np.zeros(8, np.int64), np.arange(m),
        np.eye(m)[None], np.zeros(0), np.zeros(0, np.uint8), np.zeros(n, np.bool_), -1, np.zeros((J, n)),
        np.tile(np.eye(n), (J, 1, 1)), np.full(J, 0.5), ints, reals, np.arange(m),
        np.zeros(m, np.bool_), 0.0, False, np.empty(k.out_size(J, n, m)),
        np.empty((rows + 1, width)), np.zeros(64, np.uint8), np.zeros(9, np.int64),
        np.zeros(85, np.int64), np.zeros(n + n * n + 3), np.ones(J),
    )  # fmt: skip


def warm_member() -> None:
    """:func:`~mm_estimator.io.member_step.member_message` as :class:`~mm_estimator.io.member_step.MemberStep`
    calls it (banks with and without linear models, floored and imm), its rows' reader, and
    :meth:`~mm_estimator.core.member_run.MemberRun.run` (run_rows) as the merged path calls it."""
    uni = unicycle_model('u', [0.1, 0.1]).with_initial(np.zeros(5), np.eye(5), False)
    turn = constant_turn_model('t', ('x', 'y'), 0.1, 0.01).with_initial(
        np.zeros(5), np.eye(5), False
    )
    cv = build_model('cv', 'constant_velocity', {'axes': ('x', 'y'), 'q': 0.1})
    cv = cv.with_initial(np.zeros(4), np.eye(4), False)
    M = np.array([[0.9, 0.1], [0.1, 0.9]])
    spec = np.zeros((1, member_step.O_WANT + 1), np.int64)
    for models in ((cv, uni), (uni, turn)):
        bank = AugmentedBank(models, np.full(2, 0.5), ('x', 'y', 'yaw'), 'floored', 0.01, M)
        p = bank.packing
        assert p is not None
        run = MemberRun(bank, [bank._as_layout(bank.measurement_indices(['x', 'y']))], [None],
                        [0.0], [None])  # fmt: skip
        linear = (
            (bank.inner._x, bank.inner._P, bank.inner._ints, bank.inner._reals)
            if bank.inner is not None
            else p._no_linear
        )
        tail = (p._EX, p._EP, p._ekind, p._eints, p._epar, p._eang, p._which, p._dims, p._uslots,
                p._local_flat, p._fterms, p._fcoefs, p._fcount, p._unwrap, p._fangles)  # fmt: skip
        for imm in (False, True):
            member_step.member_message(
                np.frombuffer(bytes(48), np.uint8), 1, np.zeros(0, np.int64),
                np.zeros(0, np.int64), np.zeros((1, 3)), spec,
                np.zeros((1, member_step.F_R + run.mmax**2)), np.zeros((1, run.mmax)),
                np.zeros((1, run.mmax**2)), linear + tail, run._streams, np.full(2, 0.5), 0.01,
                imm, np.zeros((1, 4)), -1, np.empty((1, run.width)),
            )  # fmt: skip
        # MemberRun.run (run_rows) too: a message the compiled call does not take (a topic's first, its
        # covariance not yet checked) goes there; its cache loaded at the node's first message held it 66 ms
        run.run(np.zeros(1, np.int64), np.array([10_000_000], np.int64), np.full((1, run.mmax), 0.1),
                np.eye(run.mmax).reshape(1, -1), np.empty((1, run.width)))  # fmt: skip
    member_step.read_rows(np.zeros((2, 3)), np.zeros(member_step.O_WANT, np.int64), np.zeros(9))


GROUPS: dict[str, tuple[Callable[[], None], tuple[Any, ...]]] = {
    'linear': (warm_linear, (k.step,)),
    'ekf': (warm_ekf, (ek.bank_step,)),
    'cdr': (warm_cdr, (cdr.decode_into, outputs.odometry_kernel)),
    'raw': (warm_raw, (raw_step.raw_step,)),
    'member': (warm_member, (member_step.member_message, member_run.run_rows)),
}
"""Group -> (its warm-up, the compiled entry points whose cache indexes tell whether the group is cached:
cold when any of them is not, since numba checks only a function's own file)."""

ALL = tuple(GROUPS)


def groups_for(bank: object) -> list[str]:
    """The groups a bank steps with: a linear FilterBank the linear kernels, the decoder and the raw path;
    any other (AugmentedBank: EKF members, augmented models, linear combinations) the EKF kernels and
    the member path too."""
    if isinstance(bank, FilterBank):
        return ['linear', 'cdr', 'raw']
    return ['linear', 'ekf', 'cdr', 'member']


def is_cached(dispatcher: Any) -> bool:
    """Whether numba's cache holds a fresh compilation of this ``@njit(cache=True)`` function (its index
    exists, is of this numba version and of the module's current source).  True when it cannot tell (a
    numba without this cache layout, or NUMBA_DISABLE_JIT): nothing is announced that may not happen."""
    try:
        return bool(dispatcher._cache._cache_file._load_index())
    except Exception:
        return True


def cold(groups: Iterable[str] = ALL) -> list[str]:
    """The groups (of ``groups``) that would compile now: their entry point is not in numba's cache."""
    return [g for g in groups if not all(is_cached(d) for d in GROUPS[g][1])]


def compiling_line(groups: Sequence[str]) -> str:
    """:data:`COMPILING` for these (cold) groups."""
    return COMPILING.format(
        seconds=sum(COMPILE_SECONDS[g] for g in groups), groups=', '.join(groups)
    )


def warm_up(groups: Iterable[str] = ALL, say: Callable[[str], None] | None = None) -> list[str]:
    """Compile (or load from the cache) the kernels of ``groups``; before compiling, ``say`` the one line
    :data:`COMPILING` (when some group's cache is cold).  Returns the groups that were cold."""
    groups = list(groups)
    unknown = sorted(set(groups) - set(GROUPS))
    if unknown:
        raise ValueError(f'unknown kernel group(s) {unknown}; known: {", ".join(GROUPS)}')
    cold_groups = cold(groups)
    if cold_groups and say is not None:
        say(compiling_line(cold_groups))
    for g in groups:
        GROUPS[g][0]()
    return cold_groups


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m mm_estimator.warmup [GROUP ...]``: warm every group (or those named); one line before
    compiling, one after; 0, or 2 for an unknown group."""
    args = list(sys.argv[1:] if argv is None else argv)
    t0 = time.monotonic()
    try:
        compiled = warm_up(args or ALL, say=lambda line: print(line, flush=True))
    except ValueError as exc:
        print(f'mm_estimator_warmup: {exc}', file=sys.stderr)
        return 2
    if compiled:
        print(f'kernels compiled in {time.monotonic() - t0:.0f} s (cached for every later start)')
    return 0


if __name__ == '__main__':
    sys.exit(main())

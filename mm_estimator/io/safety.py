"""Outputs that never destroy anything, and runs that stop cleanly on SIGINT / SIGTERM.

* Every path is checked before a bag is read (:func:`check_output_file`, :func:`check_output_bag`): an
  output equal to or inside an input (or holding one) is refused, as is an output whose directory is a
  file, missing (for files) or not writable.
* A file is written under a temporary name beside it and moved into place (:func:`write_text_atomic`).
* An output bag is written as ``<name>.partial/<name>`` beside the target and moved into place when
  complete; the bag it replaces is removed only then.  ``--overwrite`` replaces only a bag this tool
  wrote: its directory holds the marker file :data:`MARKER`, metadata.yaml and the storage files that
  metadata lists, nothing else.
* :func:`interruptible` turns SIGINT and SIGTERM into :class:`Interrupted` (a BaseException, like
  KeyboardInterrupt, so that no ``except Exception`` swallows it); inside ``with GUARD:`` (a bag write) the
  signal waits until the block is done, so a bag is never left with half a record.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import functools
import json
import os
import shutil
import signal
import sys
import tempfile
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from types import FrameType
from typing import Any

import yaml

MARKER = 'mm_estimator_output.json'
"""The file in every output bag directory this tool writes: what wrote it and whether it is complete."""
WRITTEN_BY = 'mm-estimator'


class OutputError(ValueError):
    """An output path that is refused, with the reason (exit status 2)."""


class WriteFailed(RuntimeError):
    """Writing an output failed for lack of room (disk full, quota, file-size limit), with what was
    done about it: the partial output removed, the previous one left as it was (exit status 4)."""

    status = 4


NO_ROOM = frozenset({errno.ENOSPC, errno.EFBIG, errno.EDQUOT})
"""The errors of a write that did not fit: no space left, file too large (RLIMIT_FSIZE), quota."""


def no_room(exc: BaseException) -> bool:
    """Whether ``exc`` is an OSError of a write that did not fit (:data:`NO_ROOM`)."""
    return isinstance(exc, OSError) and exc.errno in NO_ROOM


def cause(exc: OSError) -> str:
    """``No space left on device (ENOSPC)``."""
    code = errno.errorcode.get(exc.errno or 0, str(exc.errno))
    return f'{exc.strerror or os.strerror(exc.errno or 0)} ({code})'


def exits_4_when_full(command: str) -> Callable[[Callable[[Any], int]], Callable[[Any], int]]:
    """A command's ``main(args)`` that answers a write that did not fit (:class:`WriteFailed`, or an
    OSError of :data:`NO_ROOM` from a writer that does not know) with one line and exit status 4."""

    def wrap(main: Callable[[Any], int]) -> Callable[[Any], int]:
        @functools.wraps(main)
        def run(args: Any) -> int:
            try:
                return main(args)
            except WriteFailed as exc:
                print(f'mm-estimator {command}: {exc}', file=sys.stderr)
                return WriteFailed.status
            except OSError as exc:
                if not no_room(exc):
                    raise
                where = exc.filename or 'an output'
                print(
                    f'mm-estimator {command}: cannot write {where}: {cause(exc)}', file=sys.stderr
                )
                return WriteFailed.status

        return run

    return wrap


class Interrupted(BaseException):
    """SIGINT or SIGTERM arrived; ``note`` says what was kept.  Exit status 128 + signum."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum
        self.note = ''

    @property
    def name(self) -> str:
        return signal.Signals(self.signum).name

    @property
    def status(self) -> int:
        return 128 + self.signum


class _Guard:
    """``with GUARD:`` defers SIGINT / SIGTERM (under :func:`interruptible`) to the end of the block."""

    def __init__(self) -> None:
        self.depth = 0
        self.pending = 0

    def __enter__(self) -> None:
        self.depth += 1

    def __exit__(self, *exc: Any) -> None:
        self.depth -= 1
        if self.pending and not self.depth:
            signum, self.pending = self.pending, 0
            raise Interrupted(signum)

    def handler(self, signum: int, frame: FrameType | None) -> None:
        if self.depth:
            self.pending = signum
        else:
            raise Interrupted(signum)


GUARD = _Guard()


@contextlib.contextmanager
def interruptible() -> Iterator[None]:
    """SIGINT and SIGTERM raise :class:`Interrupted` in the main thread while the block runs."""
    old = {s: signal.signal(s, GUARD.handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        GUARD.pending = 0


# ----------------------------------------------------------------------------- path checks


def _related(a: Path, b: Path) -> bool:
    """Whether a equals b or one is inside the other (resolved paths)."""
    return a == b or a.is_relative_to(b) or b.is_relative_to(a)


def _resolved(path: str | Path) -> Path:
    return Path(os.path.abspath(path)).resolve()


def check_not_input(path: str | Path, what: str, inputs: Iterable[str | Path]) -> None:
    """OutputError when ``path`` is, is inside, or holds one of the inputs."""
    out = _resolved(path)
    for i in inputs:
        if _related(out, _resolved(i)):
            raise OutputError(
                f'{what} {path} would overwrite {i} (the same path, inside it or holding it), '
                'an input or another output of this run; choose another path'
            )


def _writable_dir(path: Path, what: str, target: str | Path, create: bool) -> None:
    """The directory ``path`` that will hold an output must be (or, with ``create``, become) writable."""
    probe = path
    while create and not probe.exists() and probe != probe.parent:
        probe = probe.parent
    if not probe.exists():
        raise OutputError(f'{what} {target}: directory {path} does not exist')
    if not probe.is_dir():
        raise OutputError(f'{what} {target}: {probe} is not a directory')
    if not os.access(probe, os.W_OK | os.X_OK):
        raise OutputError(f'{what} {target}: directory {probe} is not writable')


def check_output_file(
    path: str | Path, what: str, inputs: Iterable[str | Path] = (), create_dirs: bool = False
) -> None:
    """An output file (``--summary``, ``--json``, a fitted parameters file): not an input, not a directory,
    its directory existing (or creatable with ``create_dirs``) and writable."""
    p = Path(path)
    check_not_input(p, what, inputs)
    if p.is_dir():
        raise OutputError(f'{what} {path} is a directory')
    _writable_dir(p.absolute().parent, what, path, create_dirs)


def check_output_dir(path: str | Path, what: str, inputs: Iterable[str | Path] = ()) -> None:
    """An output directory (``--report``): not an input, not a file, creatable and writable."""
    p = Path(path)
    check_not_input(p, what, inputs)
    if p.exists() and not p.is_dir():
        raise OutputError(f'{what} {path} is a file, not a directory')
    _writable_dir(p.absolute(), what, path, create=True)


def written_by_us(path: str | Path, output_topics: Iterable[str] = ()) -> bool:
    """Whether ``path`` is a bag directory this tool wrote, unchanged since: the marker (or, for a bag
    written before the marker existed, metadata listing only ``output_topics``), metadata.yaml and the
    storage files metadata lists, and nothing else."""
    p = Path(path)
    if not p.is_dir() or p.is_symlink():
        return False
    try:
        meta = yaml.safe_load((p / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
        files = {str(f) for f in meta['relative_file_paths']}
        names = {q.name for q in p.iterdir()}
        if MARKER in names:
            marker = json.loads((p / MARKER).read_text())
            ours = isinstance(marker, dict) and marker.get('written_by') == WRITTEN_BY
            return ours and names == {MARKER, 'metadata.yaml', *files}
        topics = {t['topic_metadata']['name'] for t in meta['topics_with_message_count']}
    except (OSError, ValueError, yaml.YAMLError, KeyError, TypeError):
        return False
    return bool(topics) and topics <= set(output_topics) and names == {'metadata.yaml', *files}


def partial_path(path: str | Path) -> Path:
    """Where the bag for ``path`` is written until complete: ``<name>.partial/<name>`` beside it."""
    p = Path(path).absolute()
    return p.parent / f'{p.name}.partial' / p.name


def check_output_bag(
    path: str | Path,
    overwrite: bool,
    inputs: Iterable[str | Path] = (),
    output_topics: Iterable[str] = (),
) -> None:
    """An output bag directory: not an input; replaced only with ``overwrite`` and only when this tool
    wrote it (see :func:`written_by_us`); its ``.partial`` beside it free or a leftover of this tool; its
    directory writable."""
    p = Path(path)
    check_not_input(p, '--output', inputs)
    if p.exists() or p.is_symlink():
        if not written_by_us(p, output_topics):
            kind = 'directory' if p.is_dir() else 'file'
            raise OutputError(
                f'--output {path} exists and is a {kind} that mm-estimator did not write '
                f'(no {MARKER}, or other files in it); it is never replaced: choose another --output'
            )
        if not overwrite:
            raise OutputError(f'--output {path} exists; pass --overwrite to replace it')
    holder = partial_path(p).parent
    if holder.exists() and not _leftover(holder):
        raise OutputError(
            f'--output {path}: {holder} exists and is not a partial output of mm-estimator; '
            'move it away first'
        )
    _writable_dir(p.absolute().parent, '--output', path, create=True)


def _leftover(holder: Path) -> bool:
    """A ``<name>.partial`` directory holding at most the one bag this tool was writing."""
    if not holder.is_dir() or holder.is_symlink():
        return False
    inside = list(holder.iterdir())
    return not inside or (
        len(inside) == 1
        and inside[0].name == holder.name.removesuffix('.partial')
        and (written_by_us(inside[0]) or not any(inside[0].iterdir()) or _unfinished(inside[0]))
    )


def _unfinished(bag: Path) -> bool:
    """A bag directory whose writer never finished (killed): storage files and no marker yet."""
    return not (bag / MARKER).exists() and all(
        q.suffix in ('.mcap', '.yaml') for q in bag.iterdir()
    )


# ----------------------------------------------------------------------------- writing


def fsync_dir(path: str | Path) -> None:
    """Make a directory's entries (a file created, renamed or removed in it) durable."""
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_tree(path: Path) -> None:
    """fsync every file under ``path`` and every directory, deepest first (a bag before its rename)."""
    for root, _dirs, files in os.walk(path, topdown=False):
        for name in files:
            fd = os.open(Path(root) / name, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        fsync_dir(root)


def write_text_atomic(path: str | Path, text: str, what: str = 'output') -> None:
    """Write ``text`` to a temporary file beside ``path``, fsync it, move it into place (os.replace) and
    fsync the directory: after a power cut ``path`` holds the old text or the new, never a part.  A
    write that does not fit (disk full, file-size limit) removes the temporary file and raises
    :class:`WriteFailed`; ``path`` is left as it was."""
    p = Path(path)
    with GUARD:
        fd, tmp = tempfile.mkstemp(dir=p.absolute().parent, prefix=f'.{p.name}.', suffix='.tmp')
        try:
            with os.fdopen(fd, 'w') as f:
                f.write(text)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, p)
        except BaseException as exc:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            if no_room(exc):
                assert isinstance(exc, OSError)
                raise WriteFailed(
                    f'{what} {path}: {cause(exc)}; nothing was written, {path} is left as it was'
                ) from exc
            raise
        fsync_dir(p.absolute().parent)


def replace_durably(tmp: str | Path, path: str | Path) -> None:
    """Move the finished file ``tmp`` to ``path`` (beside it): fsync it, os.replace, fsync the directory."""
    fd = os.open(tmp, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)
    fsync_dir(Path(path).absolute().parent)


def prepare_partial(path: str | Path) -> Path:
    """Make ``<name>.partial/`` beside ``path`` (removing a leftover of an earlier run); returns the bag
    directory to write, ``<name>.partial/<name>`` (not yet existing)."""
    bag = partial_path(path)
    if bag.parent.exists():
        shutil.rmtree(bag.parent)  # checked by check_output_bag: empty or a leftover of this tool
    bag.parent.mkdir(parents=True)
    return bag


def mark(bag: Path, complete: bool, **info: Any) -> None:
    (bag / MARKER).write_text(
        json.dumps({'written_by': WRITTEN_BY, 'complete': complete, **info}, indent=2) + '\n'
    )


def _exchange(a: Path, b: Path) -> bool:
    """Swap the paths a and b in one atomic step (Linux renameat2 RENAME_EXCHANGE); False where the
    system or the file system cannot."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):
        return False
    AT_FDCWD, RENAME_EXCHANGE = -100, 2
    if renameat2(AT_FDCWD, os.fsencode(a), AT_FDCWD, os.fsencode(b), RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.EPERM, errno.ENOTSUP):
        return False
    raise OSError(err, os.strerror(err), str(a), None, str(b))


def commit_partial(path: str | Path, output_topics: Iterable[str] = ()) -> None:
    """Move the complete bag ``<name>.partial/<name>`` to ``path``; an existing ``path`` (checked: this
    tool's) is replaced and removed only once the new bag is in place.

    Every file of the new bag and its directory are fsynced before the rename, the directories after
    it.  An existing ``path`` is swapped with the new bag in one atomic step (renameat2
    RENAME_EXCHANGE), so that a power cut leaves the old bag or the new one at ``path``; where the file
    system cannot swap, the old bag is first moved to ``<name>.partial/<name>.old`` (a power cut in
    between leaves it there, and the next run refuses to remove it)."""
    target = Path(path).absolute()
    bag = partial_path(target)
    fsync_tree(bag)
    fsync_dir(bag.parent)
    old = None
    if target.exists():
        if not written_by_us(target, output_topics):
            raise OutputError(
                f'--output {path} changed during the run and is not replaced; the new bag is in {bag}'
            )
        if _exchange(bag, target):
            old = bag  # the old bag is now where the new one was
        else:
            old = bag.parent / f'{target.name}.old'
            os.rename(target, old)
            fsync_dir(bag.parent)
    if old is not bag:
        try:
            os.rename(bag, target)
        except OSError:
            if old is not None:
                os.rename(old, target)
            raise
    fsync_dir(target.parent)
    if old is not None:
        shutil.rmtree(old)
    os.rmdir(bag.parent)
    fsync_dir(target.parent)

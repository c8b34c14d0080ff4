"""Output safety shared by every command that writes (predict, eval, train, quickstart, sweep).

Rules (docs/reliability.md):

- ``--out`` may never be an input, contain an input or be its parent (a replace would delete it);
- an existing ``--out`` is replaced only with ``--overwrite`` and only when uq4r wrote it: the
  folder holds the marker file ``.uq4r-output``, written into every folder uq4r creates;
- a lock beside the destination (``.NAME.lock``, ``flock``) makes a second concurrent run on
  the same ``--out`` fail at start with a clear message;
- results are written into ``.NAME.partial-PID`` and published by a rename that never replaces
  what appeared meanwhile: a folder that was not there at start, or changed since, is kept
  and the new results are left visible in ``NAME.new-PID`` instead;
- temp files of dead processes (``.NAME.partial-PID``, ``.NAME.old-PID``, ``.FILE.PID.*.tmp``)
  are removed at the next start.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import re
import shutil
import signal
import sys
import time
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

from uq4r.errors import UserError

__all__ = [
    "MARKER",
    "resolve",
    "check_not_input",
    "has_marker",
    "write_marker",
    "check_destination",
    "output_lock",
    "pid_alive",
    "clean_stale",
    "clean_stale_tmp_files",
    "snapshot",
    "rename_noreplace",
    "publish",
    "AtomicOutput",
    "sigterm_as_exit",
]

MARKER = ".uq4r-output"
_STALE = re.compile(r"^\.(?P<name>.+)\.(?:partial|old)-(?P<pid>\d+)$")
_TMP = re.compile(r"^\.(?P<name>.+?)\.(?:(?P<pid>\d+)\.)?[^.]*\.tmp$")


def resolve(path: str | os.PathLike) -> Path:
    """Absolute path with ``~`` and symlinks resolved (so two spellings of one folder compare equal)."""
    return Path(path).expanduser().resolve()


def check_not_input(out: str | os.PathLike, inputs: Iterable[str | os.PathLike | None], flag: str = "--out") -> None:
    """UserError when ``out`` is one of ``inputs`` or a folder above one of them."""
    o = resolve(out)
    for inp in inputs:
        if inp is None:
            continue
        i = resolve(inp)
        if o == i:
            raise UserError(f"{flag} {o} is the input {inp}: writing there would replace it; choose another {flag}")
        if o in i.parents:
            raise UserError(
                f"{flag} {o} contains the input {i}: replacing it would delete the input; choose another {flag}"
            )


def has_marker(folder: str | os.PathLike) -> bool:
    """True when ``folder`` holds uq4r's marker file (uq4r wrote it)."""
    return (Path(folder) / MARKER).is_file()


def write_marker(folder: str | os.PathLike, command: str) -> Path:
    """Write the marker that lets a later ``--overwrite`` replace this folder."""
    from uq4r._version import __version__

    path = Path(folder) / MARKER
    info = {
        "written_by": f"uq4r {command}",
        "uq4r_version": __version__,
        "pid": os.getpid(),
        "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }
    path.write_text(json.dumps(info) + "\n")
    return path


def check_destination(out: str | os.PathLike, overwrite: bool, flag: str = "--out") -> None:
    """UserError unless ``out`` is absent, or ``overwrite`` is set and uq4r wrote ``out``."""
    out = Path(out)
    if not os.path.lexists(out):
        return
    if out.is_symlink():
        raise UserError(f"{flag} {out} is a symbolic link; give the folder it points to, or another {flag}")
    if not out.is_dir():
        raise UserError(f"{flag} {out} exists and is not a folder; choose another {flag}")
    if not overwrite:
        raise UserError(f"output folder {out} exists; pass --overwrite to replace it")
    if not has_marker(out):
        raise UserError(
            f"--overwrite replaces only folders uq4r wrote, and {out} has no {MARKER} marker; "
            f"move it away or choose another {flag}"
        )


def pid_alive(pid: int) -> bool:
    """Whether a process with this id exists (on this machine)."""
    if pid <= 0:
        return False
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's live process
        return True
    except OSError:
        return False
    return True


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        path.unlink(missing_ok=True)


def clean_stale(out: str | os.PathLike) -> list[Path]:
    """Remove ``.NAME.partial-PID`` / ``.NAME.old-PID`` beside ``out`` whose process is gone -> removed paths."""
    out = Path(out)
    removed: list[Path] = []
    if not out.parent.is_dir():
        return removed
    for p in out.parent.iterdir():
        m = _STALE.match(p.name)
        if m and m.group("name") == out.name and not pid_alive(int(m.group("pid"))):
            _remove(p)
            removed.append(p)
    return removed


def clean_stale_tmp_files(folder: str | os.PathLike) -> list[Path]:
    """Remove ``.FILE.PID.*.tmp`` of dead processes (and PID-less ones of older versions) in ``folder``."""
    folder = Path(folder)
    removed: list[Path] = []
    if not folder.is_dir():
        return removed
    for p in folder.iterdir():
        m = _TMP.match(p.name)
        if m and p.is_file() and (m.group("pid") is None or not pid_alive(int(m.group("pid")))):
            p.unlink(missing_ok=True)
            removed.append(p)
    return removed


class _Lock:
    """An exclusive ``flock`` on ``.NAME.lock`` beside the destination; released (and removed) on exit."""

    def __init__(self, out: Path) -> None:
        self.out = out
        self.path = out.parent / f".{out.name}.lock"
        self.fd: int | None = None

    def acquire(self) -> None:
        try:
            import fcntl
        except ImportError:  # Windows: no flock; concurrent runs are not detected there
            return
        self.out.parent.mkdir(parents=True, exist_ok=True)
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                holder = _read_pid(self.path)
                who = f" (process {holder})" if holder else ""
                raise UserError(
                    f"another uq4r run{who} is writing {self.out} right now; wait for it or choose another --out"
                ) from None
            except OSError as err:
                os.close(fd)
                if err.errno in (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS):  # e.g. some network file systems
                    print(
                        f"uq4r: warning: cannot lock {self.path} ({err.strerror}); concurrent runs on this "
                        "folder are not detected",
                        file=sys.stderr,
                    )
                    return
                raise
            # the holder before us may have removed the file after we opened it: lock the live one
            try:
                same = os.stat(self.path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:
                os.ftruncate(fd, 0)
                os.write(fd, str(os.getpid()).encode())
                self.fd = fd
                return
            os.close(fd)

    def release(self) -> None:
        if self.fd is None:
            return
        with contextlib.suppress(OSError):
            os.unlink(self.path)  # while still holding it, so no one locks a file about to vanish
        os.close(self.fd)
        self.fd = None


def _read_pid(path: Path) -> int | None:
    try:
        return int(path.read_text().strip() or 0) or None
    except (OSError, ValueError):
        return None


@contextlib.contextmanager
def output_lock(out: str | os.PathLike) -> Iterator[Path]:
    """Hold the destination lock of ``out`` for the ``with`` body; UserError if another run holds it."""
    lock = _Lock(resolve(out))
    lock.acquire()
    try:
        yield lock.path
    finally:
        lock.release()


def snapshot(folder: str | os.PathLike) -> dict[str, tuple[int, int]]:
    """{relative path: (size, mtime_ns)} of every entry below ``folder`` (to notice changes)."""
    root = Path(folder)
    out: dict[str, tuple[int, int]] = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for name in dirnames + filenames:
            p = Path(dirpath) / name
            try:
                st = p.lstat()
            except FileNotFoundError:
                continue
            out[p.relative_to(root).as_posix()] = (
                st.st_size if not p.is_dir() else 0,
                st.st_mtime_ns if not p.is_dir() else 0,
            )
    return out


def _first_change(before: dict[str, tuple[int, int]], now: dict[str, tuple[int, int]]) -> str | None:
    for k in sorted(set(before) | set(now)):
        if before.get(k) != now.get(k):
            return f"'{k}' was {'added' if k not in before else 'removed' if k not in now else 'modified'}"
    return None


def rename_noreplace(src: str | os.PathLike, dst: str | os.PathLike) -> None:
    """Rename ``src`` to ``dst``; FileExistsError if ``dst`` exists (atomic on Linux via renameat2)."""
    src_b, dst_b = os.fsencode(src), os.fsencode(dst)
    if sys.platform.startswith("linux"):
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        fn = getattr(libc, "renameat2", None)
        if fn is not None:
            AT_FDCWD, RENAME_NOREPLACE = -100, 1
            if fn(AT_FDCWD, src_b, AT_FDCWD, dst_b, RENAME_NOREPLACE) == 0:
                return
            e = ctypes.get_errno()
            if e == errno.EEXIST:
                raise FileExistsError(e, os.strerror(e), os.fsdecode(dst_b))
            if e not in (errno.ENOSYS, errno.EINVAL):  # EINVAL: the file system lacks the flag
                raise OSError(e, os.strerror(e), os.fsdecode(src_b))
    if os.path.lexists(dst_b):
        raise FileExistsError(errno.EEXIST, "exists", os.fsdecode(dst_b))
    os.rename(src_b, dst_b)  # POSIX: never replaces a non-empty folder


def publish(tmp: str | os.PathLike, out: str | os.PathLike, before: dict[str, tuple[int, int]] | None) -> None:
    """Move the finished ``tmp`` folder to ``out``; ``before``: snapshot of ``out`` at start (None: absent).

    ``out`` is replaced only if it is unchanged since ``before``; otherwise nothing is replaced,
    the results are kept in ``NAME.new-PID`` and a UserError says where.
    """
    tmp, out = Path(tmp), Path(out)
    pid = os.getpid()

    def keep(reason: str) -> UserError:
        kept = out.parent / f"{out.name}.new-{pid}"
        os.rename(tmp, kept)
        return UserError(f"{out} {reason} while this run wrote; nothing was replaced, the new results are in {kept}")

    old: Path | None = None
    if os.path.lexists(out):
        if before is None:
            raise keep("appeared")
        change = _first_change(before, snapshot(out))
        if change or not has_marker(out):
            raise keep(f"changed ({change or 'its marker is gone'})")
        old = out.parent / f".{out.name}.old-{pid}"
        _remove(old)
        os.rename(out, old)
    try:
        rename_noreplace(tmp, out)
    except FileExistsError:
        raise keep("appeared") from None
    if old is not None:
        change = _first_change(before or {}, snapshot(old))
        if change:  # written into between the check and the swap: keep it where the user can see it
            previous = out.parent / f"{out.name}.previous-{pid}"
            os.rename(old, previous)
            print(
                f"uq4r: warning: {out} changed during the swap ({change}); the previous folder is kept as {previous}",
                file=sys.stderr,
            )
        else:
            shutil.rmtree(old, ignore_errors=True)


class AtomicOutput:
    """``with AtomicOutput(out, "predict", overwrite, inputs) as tmp:`` write into ``tmp``; published on success.

    Entering checks the paths, takes the lock, removes stale temp folders and creates ``tmp``
    (with the marker); leaving publishes it (see :func:`publish`) or, on an error, removes it.
    """

    def __init__(
        self,
        out: str | os.PathLike,
        command: str,
        overwrite: bool = False,
        inputs: Iterable[str | os.PathLike | None] = (),
    ) -> None:
        self.out = resolve(out)
        self.command = command
        self.overwrite = bool(overwrite)
        self.inputs = list(inputs)
        self.tmp = self.out.parent / f".{self.out.name}.partial-{os.getpid()}"
        self._lock = _Lock(self.out)
        self._before: dict[str, tuple[int, int]] | None = None

    def __enter__(self) -> Path:
        check_not_input(self.out, self.inputs)
        check_destination(self.out, self.overwrite)
        self.out.parent.mkdir(parents=True, exist_ok=True)
        self._lock.acquire()
        try:
            clean_stale(self.out)
            check_destination(self.out, self.overwrite)  # again: it may have changed before we held the lock
            self._before = snapshot(self.out) if os.path.lexists(self.out) else None
            _remove(self.tmp)
            self.tmp.mkdir()
            write_marker(self.tmp, self.command)
        except BaseException:
            self._lock.release()
            raise
        return self.tmp

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        try:
            if exc_type is None:
                publish(self.tmp, self.out, self._before)
        finally:
            if self.tmp.exists():
                _remove(self.tmp)
            self._lock.release()


@contextlib.contextmanager
def sigterm_as_exit() -> Iterator[None]:
    """Turn SIGTERM into ``SystemExit(143)`` for the ``with`` body, so ``finally`` clean-ups run.

    The exit raised by the handler can land inside a library's own clean-up (OmegaConf building a
    node, for one) and come out as another error; whatever leaves the body after a SIGTERM is
    turned back into ``SystemExit(143)``, so the caller sees a kill, not a config error.
    """
    received: list[int] = []

    def handler(signum: int, frame: Any) -> None:
        received.append(signum)
        raise SystemExit(128 + signum)

    try:
        prev = signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not the main thread: leave signals alone
        yield
        return
    try:
        yield
    except BaseException as e:
        if received and not (isinstance(e, SystemExit) and e.code == 128 + received[0]):
            raise SystemExit(128 + received[0]) from e
        raise
    finally:
        signal.signal(signal.SIGTERM, prev)

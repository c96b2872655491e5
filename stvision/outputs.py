"""Safe output files: checked before any work, written whole or not at all.

Every file a command writes goes through this module, with one policy:

1. **Checked before the work starts** (:func:`check_outputs`): an output that is also an
   input (the same resolved path, or the same inode through a link) is refused; two
   outputs naming one file (``-o X --plot X``) are refused; an existing output is refused
   unless ``--force`` is given; a folder that cannot be written to is refused. Each
   refusal is an :class:`OutputError` (exit status 2) naming the option and the file.
2. **Written whole or not at all**: the content goes to a temporary name in the same
   folder (``.NAME.<random>.tmp<suffix>``, or ``NAME.part`` for recordings that stream
   for a long time, so that what a crash leaves is easy to find), is flushed and fsynced,
   and only then renamed over ``NAME`` (:class:`AtomicFile`, :func:`atomic_path`). A write
   that fails (disk full, I/O error, the writer raising) removes the temporary, leaves an
   earlier ``NAME`` untouched and raises :class:`OutputError` (exit status 2, no "wrote"
   message).
3. **Folders** (``synth -o DIR``, ``simulate -o DIR``) are built in a staging folder
   (:class:`StagedDir`): a new folder appears at once, complete; in an existing folder
   (which needs ``--force`` unless it is empty) each file is renamed into place, and files
   the command does not write are left alone.
4. Special files that cannot be replaced (``/dev/null``, ``/dev/full``, a pipe) are
   written straight through; a failing write there is still an error.

SIGTERM and SIGHUP are made to behave like Ctrl-C (:func:`terminate_like_interrupt`), so a
command that keeps what it measured on Ctrl-C does the same when a service manager or a
closing terminal stops it.

References
----------
POSIX ``rename(2)``: "If the link named by the new argument exists, it shall be removed and
old renamed to new ... a link named new shall remain visible to other threads throughout
the renaming operation". ``fsync(2)`` of the file, then of its folder, makes the new name
durable (Linux ``fsync(2)`` manual, "Notes").
"""

from __future__ import annotations

import contextlib
import errno
import logging
import os
import secrets
import shutil
import signal
import stat
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from types import FrameType, TracebackType
from typing import IO, Any

from stvision.errors import UserError

__all__ = [
    "OutputError",
    "output_error",
    "FORCE_HELP",
    "add_force_argument",
    "check_outputs",
    "check_output_dir",
    "AtomicFile",
    "atomic_path",
    "StagedDir",
    "is_special",
    "terminate_like_interrupt",
    "restore_signals",
    "last_signal",
]

log = logging.getLogger(__name__)

#: The one ``--force`` help text every command uses.
FORCE_HELP = (
    "replace existing output files (without it an existing output is an error; outputs are "
    "written to a temporary name and renamed into place only when complete)"
)


class OutputError(UserError):
    """An output that is refused before the work starts, or that could not be written."""


def add_force_argument(parser: Any) -> None:
    """Add the uniform ``--force`` option (:data:`FORCE_HELP`)."""
    parser.add_argument("--force", action="store_true", help=FORCE_HELP)


def is_special(path: str | os.PathLike[str]) -> bool:
    """True when ``path`` exists and is neither a regular file nor a folder (a device, a
    pipe, a socket): it is written straight through, never replaced."""
    try:
        mode = os.stat(path).st_mode
    except OSError:
        return False
    return not (stat.S_ISREG(mode) or stat.S_ISDIR(mode))


def _same(a: Path, b: Path) -> bool:
    if os.path.realpath(a) == os.path.realpath(b):
        return True
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def _label(option: str, path: Path) -> str:
    return f"{option} {path}" if option else str(path)


def _probe_folder(path: Path, option: str) -> None:
    """Refuse an output whose folder cannot hold it (missing ancestors are created later)."""
    parent = path.parent
    while not parent.exists():
        if parent.parent == parent:
            break
        parent = parent.parent
    if not parent.is_dir():
        raise OutputError(f"cannot write {_label(option, path)}: {parent} is not a folder")
    if path.parent.exists():
        try:
            fd, probe = _mkstemp(path)
        except OSError as exc:
            raise OutputError(
                f"cannot write {_label(option, path)}: {exc.strerror or exc}"
            ) from None
        os.close(fd)
        os.unlink(probe)
    elif not os.access(parent, os.W_OK | os.X_OK):
        raise OutputError(f"cannot write {_label(option, path)}: {parent} is not writable")


def check_outputs(
    outputs: Mapping[str, str | os.PathLike[str] | None],
    *,
    inputs: Iterable[str | os.PathLike[str] | None] = (),
    force: bool = False,
) -> None:
    """Refuse unsafe outputs before any work starts (see the module docstring).

    Parameters
    ----------
    outputs : mapping of str to path or None
        Option name (``"-o"``, ``"--plot"``) -> output file; None entries are skipped.
    inputs : iterable of paths
        Files the command reads (videos, camera, targets, board, images); entries that do
        not exist (a camera index, a glob) are ignored.
    force : bool
        Allow replacing existing outputs.

    Raises
    ------
    OutputError
        Naming the option and the file.
    """
    ins = [Path(p) for p in inputs if p is not None and str(p) != "" and Path(p).exists()]
    seen: list[tuple[str, Path]] = []
    for option, p in outputs.items():
        if p is None:
            continue
        path = Path(p).expanduser()
        for other_opt, other in seen:
            if _same(path, other):
                raise OutputError(
                    f"{_label(option, path)} and {_label(other_opt, other)} name the same file: "
                    "give each output its own name"
                )
        seen.append((option, path))
        for src in ins:
            if _same(path, src):
                raise OutputError(
                    f"{_label(option, path)} is an input of this command: refusing to overwrite "
                    "it (choose another output name)"
                )
        if path.is_dir():
            raise OutputError(f"cannot write {_label(option, path)}: it is a folder")
        if is_special(path):
            continue  # /dev/null, a pipe: written straight through
        if path.exists() and not force:
            raise OutputError(
                f"{_label(option, path)} exists: give --force to replace it (it is replaced "
                "only once the new file is complete)"
            )
        _probe_folder(path, option)


def check_output_dir(
    path: str | os.PathLike[str],
    *,
    option: str = "-o",
    inputs: Iterable[str | os.PathLike[str] | None] = (),
    force: bool = False,
) -> None:
    """Refuse an output folder that is a file, holds an input, or is not empty without
    ``force`` (see :class:`StagedDir`).

    Raises
    ------
    OutputError
        Naming the option and the folder.
    """
    d = Path(path).expanduser()
    if d.exists() and not d.is_dir():
        raise OutputError(f"{_label(option, d)}: exists and is not a folder")
    for p in inputs:
        if p is None or not Path(p).exists():
            continue
        if os.path.realpath(p) == os.path.realpath(d):
            raise OutputError(f"{_label(option, d)} is an input of this command")
    if d.is_dir() and any(d.iterdir()) and not force:
        raise OutputError(
            f"{_label(option, d)} exists and is not empty: give --force to replace the files "
            "this command writes there (other files are left alone)"
        )
    _probe_folder(d / ".probe", option)


def _mkstemp(path: Path, *, part: bool = False, replace_part: bool = True) -> tuple[int, Path]:
    """Create the temporary file of ``path`` in its folder; ``(fd, temporary path)``."""
    if part:
        tmp = path.with_name(path.name + ".part")
        flags = os.O_WRONLY | os.O_CREAT | os.O_TRUNC | (0 if replace_part else os.O_EXCL)
        return os.open(tmp, flags | getattr(os, "O_CLOEXEC", 0), 0o644), tmp
    for _ in range(100):
        tmp = path.with_name(f".{path.stem}.{secrets.token_hex(4)}.tmp{path.suffix}")
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0))
        except FileExistsError:
            continue
        os.fchmod(fd, 0o644 & ~_umask())
        return fd, tmp
    raise FileExistsError(errno.EEXIST, "no free temporary name", str(path))


def _umask() -> int:
    old = os.umask(0o022)
    os.umask(old)
    return old


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:  # pragma: no cover - not every system opens folders
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover - some filesystems refuse fsync on folders
        pass
    finally:
        os.close(fd)


def output_error(path: Path, exc: BaseException, existed: bool = False) -> OutputError:
    """The :class:`OutputError` for a failed write of ``path`` (``existed``: an earlier file
    is kept)."""
    why = getattr(exc, "strerror", None) or str(exc) or type(exc).__name__
    kept = f"; the earlier {path.name} is untouched" if existed else ""
    return OutputError(f"cannot write {path}: {why} (nothing was written{kept})")


class AtomicFile:
    """A file written under a temporary name and renamed over ``path`` by :meth:`commit`.

    Parameters
    ----------
    path : str or Path
        The final name. Missing parent folders are created.
    mode : str
        ``"w"`` (text) or ``"wb"`` (binary).
    part : bool
        Use ``NAME.part`` as the temporary name (long recordings: what a crash leaves is
        found next to the intended file) instead of a hidden random name.
    encoding, newline : str, optional
        For text mode.

    Use as a context manager (commit on success, abort on an exception), or call
    :meth:`commit` / :meth:`abort`. :attr:`file` is the open file object; :meth:`fileno`
    gives its descriptor for unbuffered writers.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        mode: str = "w",
        *,
        part: bool = False,
        encoding: str | None = "utf-8",
        newline: str | None = "",
    ) -> None:
        self.path = Path(path)
        self.direct = is_special(self.path)
        self._existed = self.path.exists() and not self.direct
        try:
            if self.direct:
                fd = os.open(self.path, os.O_WRONLY | getattr(os, "O_CLOEXEC", 0))
                self.tmp = self.path
            else:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                fd, self.tmp = _mkstemp(self.path, part=part)
        except OSError as exc:
            raise output_error(self.path, exc, self._existed) from None
        if "b" in mode:
            self.file: IO[Any] = os.fdopen(fd, mode)
        else:
            self.file = os.fdopen(fd, mode, encoding=encoding, newline=newline)
        self.done = False

    def fileno(self) -> int:
        return self.file.fileno()

    def write(self, data: Any) -> int:
        """Write to the temporary file; an :class:`OSError` is turned into
        :class:`OutputError` after removing the temporary."""
        try:
            return self.file.write(data)
        except OSError as exc:
            self.abort()
            raise output_error(self.path, exc, self._existed) from None

    def flush(self) -> None:
        try:
            self.file.flush()
        except OSError as exc:
            self.abort()
            raise output_error(self.path, exc, self._existed) from None

    def commit(self) -> Path:
        """Flush, fsync, close and rename into place; returns the final path.

        Raises
        ------
        OutputError
            The data could not be written whole (the temporary is removed).
        """
        if self.done:
            return self.path
        try:
            self.file.flush()
            if not self.direct:
                os.fsync(self.file.fileno())
            self.file.close()
            if not self.direct:
                os.replace(self.tmp, self.path)
                _fsync_dir(self.path.parent)
        except OSError as exc:
            self.abort()
            raise output_error(self.path, exc, self._existed) from None
        self.done = True
        return self.path

    def abort(self) -> None:
        """Close and remove the temporary (an earlier file at ``path`` is untouched)."""
        if self.done:
            return
        self.done = True
        with contextlib.suppress(OSError, ValueError):
            self.file.close()
        if not self.direct:
            with contextlib.suppress(OSError):
                os.unlink(self.tmp)

    def __enter__(self) -> AtomicFile:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc_type is None:
            self.commit()
        else:
            self.abort()


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """A temporary path (same folder, same suffix) for a writer that takes a file name
    (``savefig``, ``np.savetxt``, a YAML writer); on leaving the block the file is
    fsynced and renamed to ``path``. An exception in the block, or a missing or unreadable
    temporary, removes it and raises :class:`OutputError` (other exceptions propagate
    unchanged after the clean-up).

    Examples
    --------
    >>> with atomic_path("plot.png") as tmp:  # doctest: +SKIP
    ...     fig.savefig(tmp)
    """
    final = Path(path)
    if is_special(final):
        try:
            yield final
        except OSError as exc:
            raise output_error(final, exc) from None
        return
    existed = final.exists()
    try:
        final.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = _mkstemp(final)
        os.close(fd)
    except OSError as exc:
        raise output_error(final, exc, existed) from None
    try:
        yield tmp
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, final)
        _fsync_dir(final.parent)
    except OSError as exc:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise output_error(final, exc, existed) from None
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


class StagedDir:
    """Build the files of an output folder in a staging folder, then move them in.

    Parameters
    ----------
    path : str or Path
        The output folder. When it does not exist the staging folder is made beside it
        and renamed to it in one step; when it exists, each staged file is renamed over
        the file of the same name in it (other files stay).

    Use :attr:`staging` as the folder to write into, then :meth:`commit` (or use the
    object as a context manager: commit on success, remove the staging on an exception).
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        if self.path.exists() and not self.path.is_dir():
            raise OutputError(f"{self.path}: exists and is not a folder")
        self._existed = self.path.is_dir()
        base = self.path if self._existed else self.path.parent
        try:
            base.mkdir(parents=True, exist_ok=True)
            self.staging = base / f".{self.path.name}.{secrets.token_hex(4)}.tmp"
            self.staging.mkdir()
        except OSError as exc:
            raise output_error(self.path, exc, self._existed) from None
        self.done = False

    def _files(self) -> list[Path]:
        return sorted(p for p in self.staging.rglob("*") if p.is_file())

    def commit(self) -> Path:
        """fsync every staged file and move it into place; returns the folder.

        Raises
        ------
        OutputError
            A file could not be written whole (the staging folder is removed).
        """
        if self.done:
            return self.path
        try:
            for f in self._files():
                fd = os.open(f, os.O_RDONLY)
                try:
                    os.fsync(fd)
                finally:
                    os.close(fd)
            if not self._existed:
                os.replace(self.staging, self.path)
                _fsync_dir(self.path.parent)
            else:
                for f in self._files():
                    dest = self.path / f.relative_to(self.staging)
                    if dest.is_dir():
                        raise IsADirectoryError(errno.EISDIR, "is a folder", str(dest))
                    dest.parent.mkdir(parents=True, exist_ok=True)
                    os.replace(f, dest)
                    _fsync_dir(dest.parent)
                shutil.rmtree(self.staging, ignore_errors=True)
        except OSError as exc:
            self.abort()
            raise output_error(self.path, exc, False) from None
        self.done = True
        return self.path

    def abort(self) -> None:
        """Remove the staging folder (the output folder is as it was)."""
        if self.done:
            return
        self.done = True
        shutil.rmtree(self.staging, ignore_errors=True)

    def __enter__(self) -> StagedDir:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc_type is None:
            self.commit()
            return
        self.abort()
        if isinstance(exc, OSError):  # a writer failed (disk full): a clear error
            raise output_error(self.path, exc) from None


_last_signal: int | None = None


def last_signal() -> int | None:
    """The last SIGTERM/SIGHUP received since :func:`terminate_like_interrupt` (or None)."""
    return _last_signal


def _raise_interrupt(signum: int, frame: FrameType | None) -> None:
    global _last_signal
    _last_signal = signum
    # worker processes of a pool do not get the signal sent to this process alone: pass
    # it on as Ctrl-C, so each keeps what it measured as it would on a terminal's Ctrl-C
    try:
        import multiprocessing

        for child in multiprocessing.active_children():
            with contextlib.suppress(OSError, ValueError):
                if child.pid:
                    os.kill(child.pid, signal.SIGINT)
    except Exception:  # pragma: no cover - never fail inside a signal handler
        pass
    raise KeyboardInterrupt(f"signal {signal.Signals(signum).name}")


def terminate_like_interrupt() -> dict[int, Any]:
    """Make SIGTERM and SIGHUP raise :class:`KeyboardInterrupt` in the main thread, as
    Ctrl-C does (what was measured is kept, recordings are finalised, end-of-stream
    datagrams are sent). Call from the main thread only; returns the previous handlers
    (give them to :func:`restore_signals`)."""
    global _last_signal
    _last_signal = None
    old: dict[int, Any] = {}
    for name in ("SIGTERM", "SIGHUP"):
        sig = getattr(signal, name, None)
        if sig is not None:
            old[sig] = signal.signal(sig, _raise_interrupt)
    return old


def restore_signals(handlers: Mapping[int, Any]) -> None:
    """Put back the handlers returned by :func:`terminate_like_interrupt`."""
    for sig, h in handlers.items():
        with contextlib.suppress(ValueError, TypeError):
            signal.signal(sig, h if h is not None else signal.SIG_DFL)

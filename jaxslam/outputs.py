"""Where and how the commands write their outputs, and what an interruption leaves behind.

- :func:`prepare_output` checks an output location before any work: its parent folders are
  created (with the user's umask), a probe is written there, and temporaries that dead
  processes left there are removed. A location that cannot be written fails in one line at
  once, not after minutes of computing.
- Outputs are written to hidden temporaries beside their target (:func:`atomic_directory`,
  :func:`write_text_atomic`), named ``.<target>.tmp-<host>-<pid>-<random>``, and renamed into
  place. A process killed part-way (SIGKILL) leaves its temporary behind; the next run that
  writes into the same folder removes it (the pid is no longer alive). A folder moved aside
  (``.old-``) whose target is missing is renamed back instead.
- A folder written by a command carries a marker (:data:`MARKER`, the command's name), and a
  file a command wrote a sidecar marker (``.<name>.jaxslam-output``): the commands replace
  only what they wrote themselves (:func:`check_replaceable_dir`, :func:`check_replaceable_file`).
- :func:`interrupt_handling` turns SIGINT and SIGTERM into :class:`Interrupted` (a
  ``KeyboardInterrupt``) at the next Python instruction; where none comes (a long XLA
  computation) a watchdog thread removes this process's temporaries and ends it after
  :data:`GRACE_S` seconds, or at once at a second signal, with exit status 128 + the signal
  number. One that a finaliser or a callback swallowed (JAX's garbage collection callback)
  is raised again at the next Python call.

Standard library only: ``jaxslam.__main__`` uses it before JAX is imported.
"""

from __future__ import annotations

import codecs
import errno
import hashlib
import os
import re
import secrets
import select
import shutil
import signal
import socket
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

MARKER = ".jaxslam-output"
GRACE_S = 3.0

_HOST = hashlib.sha256(socket.gethostname().encode("utf-8", "surrogateescape")).hexdigest()[:6]
_TEMP = re.compile(
    r"\.(?P<name>.+)\.(?P<kind>tmp|old)-(?P<host>[0-9a-f]{6})-(?P<pid>\d{1,10})-[0-9a-f]{8}"
    r"(?:\.[A-Za-z0-9]{1,8})?"
)
_lock = threading.RLock()  # held while a finished output is swapped into place
_live: set[Path] = set()  # this process's temporaries: removed if a signal ends it
_received: list[int] = []  # signals received while interrupt handling is on
_state = {"depth": 0, "reported": False}


# ---------------------------------------------------------------------------------------------
# locations


def absolute(path: str | os.PathLike) -> Path:
    """``path`` made absolute and normalised (``.``, ``..``) without following links, so that
    ``Path('.')`` has a name and a parent."""
    return Path(os.path.abspath(os.fspath(path)))


def temp_path(target: Path, kind: str = "tmp", suffix: str = "") -> Path:
    """A fresh hidden sibling of ``target`` that names this host and process."""
    rand = secrets.token_hex(4)
    return target.with_name(f".{target.name}.{kind}-{_HOST}-{os.getpid()}-{rand}{suffix}")


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError, ValueError):
        return True  # someone else's process (or not a pid we can ask about): keep
    return True


def remove_stale_temporaries(folder: str | os.PathLike) -> list[Path]:
    """Remove the temporaries that processes of this host, no longer alive, left in
    ``folder`` (a folder moved aside whose target is missing is renamed back); return them."""
    folder = Path(folder)
    try:
        entries = list(os.scandir(folder))
    except OSError:
        return []
    done = []
    for entry in entries:
        m = _TEMP.fullmatch(entry.name)
        if m is None or m["host"] != _HOST or _alive(int(m["pid"])):
            continue
        path = Path(entry.path)
        target = folder / m["name"]
        try:
            if m["kind"] == "old" and not (target.exists() or target.is_symlink()):
                os.rename(path, target)  # killed between the two renames of a swap
            elif entry.is_dir(follow_symlinks=False):
                shutil.rmtree(path)
            else:
                path.unlink()
        except OSError:
            continue
        done.append(path)
    return done


def _first_non_dir(path: Path) -> Path | None:
    for p in [path, *path.parents][::-1]:
        if p.exists() and not p.is_dir():
            return p
    return None


def prepare_output(path: str | os.PathLike) -> Path:
    """Check, before any work, that ``path`` can be written: create its parent folders (the
    user's umask applies), write and remove a probe beside it, and remove the temporaries
    that dead processes left there. Returns ``path`` made absolute.

    Raises:
      OSError (with ``filename``): a parent is a file, or the folder cannot be written.
    """
    target = absolute(path)
    if not target.name:
        raise IsADirectoryError(errno.EISDIR, "cannot be an output (a file system root)", str(path))
    parent = target.parent
    bad = _first_non_dir(parent)
    if bad is not None:
        raise NotADirectoryError(errno.ENOTDIR, "is not a directory", str(bad))
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise type(e)(
            e.errno, f"cannot create the output folder ({e.strerror})", str(parent)
        ) from None
    probe = temp_path(target)
    try:
        os.mkdir(probe)
        os.rmdir(probe)
    except OSError as e:
        raise type(e)(e.errno, f"cannot write here ({e.strerror})", str(parent)) from None
    remove_stale_temporaries(parent)
    return target


def _mark_text(command: str) -> str:
    return f"{command}\n"


def check_replaceable_dir(target: str | os.PathLike, command: str) -> None:
    """Refuse (``FileExistsError``) unless ``target`` is absent, empty, or a folder that
    ``command`` wrote (it carries :data:`MARKER` naming ``command``)."""
    target = Path(target)
    if target.is_symlink() or (target.exists() and not target.is_dir()):
        raise FileExistsError(f"{target}: exists and is not a directory; not replacing it")
    if not target.is_dir() or not any(target.iterdir()):
        return
    marker = target / MARKER
    try:
        ok = marker.is_file() and marker.read_text().strip() == command
    except (OSError, UnicodeDecodeError):
        ok = False
    if not ok:
        raise FileExistsError(
            f"{target}: exists and was not written by {command} (no {MARKER} of it); "
            "not replacing it: choose another --out or remove it"
        )


def sidecar(path: Path) -> Path:
    """The hidden marker file beside ``path`` that names the command which wrote it."""
    return path.with_name(f".{path.name}{MARKER}")


def check_replaceable_file(path: str | os.PathLike, command: str, others=()) -> None:
    """Refuse (``FileExistsError``) to replace ``path`` (and ``others``, written with it)
    unless they are absent or ``command`` wrote ``path`` (its sidecar marker names it)."""
    path = Path(path)
    for p in (path, *others):
        if p.is_symlink() or (p.exists() and not p.is_file()):
            raise FileExistsError(f"{p}: exists and is not a regular file; not replacing it")
    existing = [p for p in (path, *others) if p.exists()]
    if not existing:
        return
    try:
        ok = sidecar(path).read_text().strip() == command
    except (OSError, UnicodeDecodeError):
        ok = False
    if not ok:
        raise FileExistsError(
            f"{existing[0]}: exists and was not written by {command}; not replacing it: "
            "choose another --out or remove it"
        )


def mark_file(path: str | os.PathLike, command: str) -> None:
    """Record that ``command`` wrote ``path`` (its sidecar marker)."""
    write_text_atomic(sidecar(Path(path)), _mark_text(command))


def check_not_input(written, inputs) -> None:
    """Refuse (``FileExistsError``) where a file to write is one of the command's inputs (a
    file, or a file inside an input folder)."""
    resolved = [Path(p).resolve() for p in inputs]
    for w in written:
        rw = Path(w).resolve()
        for p, rp in zip(inputs, resolved, strict=True):
            if rw == rp or (rp.is_dir() and rw.parent == rp and rw.exists()):
                raise FileExistsError(
                    f"{w}: is an input of this command ({p}); not overwriting it: "
                    "choose another --out"
                )


# ---------------------------------------------------------------------------------------------
# atomic writers


def _swap(tmp: Path, target: Path) -> None:
    with _lock:
        check_not_interrupted()
        if not (target.exists() or target.is_symlink()):
            os.rename(tmp, target)
            return
        old = temp_path(target, "old")
        _live.add(old)
        os.rename(target, old)
        try:
            os.rename(tmp, target)
        except BaseException:
            os.rename(old, target)
            raise
    try:
        if old.is_dir() and not old.is_symlink():
            shutil.rmtree(old, ignore_errors=True)
        else:
            old.unlink(missing_ok=True)
    finally:
        _live.discard(old)


@contextmanager
def atomic_directory(target: str | os.PathLike, marker: str | None = None):
    """Yield a fresh temporary folder beside ``target`` (mode from the user's umask) that
    replaces ``target`` only if the block succeeds (and no signal came meanwhile); with
    ``marker``, the folder gets :data:`MARKER` naming the command that wrote it."""
    target = prepare_output(target)
    tmp = temp_path(target)
    _live.add(tmp)
    try:
        os.mkdir(tmp)  # 0o777 & ~umask, unlike tempfile.mkdtemp's 0o700
        yield tmp
        if marker is not None:
            (tmp / MARKER).write_text(_mark_text(marker))
        _swap(tmp, target)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        _live.discard(tmp)


@contextmanager
def atomic_file(path: str | os.PathLike, suffix: str = ""):
    """Yield a temporary file path beside ``path`` that replaces it if the block succeeds
    (``suffix``: an extension the writer needs, e.g. ``.png``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_path(path, suffix=suffix)
    _live.add(tmp)
    try:
        yield tmp
        with _lock:
            os.replace(tmp, path)
    finally:
        _live.discard(tmp)
        tmp.unlink(missing_ok=True)


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file beside it and a rename: a reader,
    or an interruption, sees the old file or the new one, never a half-written one."""
    with atomic_file(path) as tmp:
        with open(tmp, "w") as fh:
            fh.write(text)


# ---------------------------------------------------------------------------------------------
# interruptions


class Interrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM arrived; ``exit_status`` is 128 + the signal number."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum
        self.exit_status = 128 + signum


def interrupted() -> int | None:
    """The first signal received while interrupt handling is on (None if none), whether
    Python's handler has run yet or only the watchdog has seen it."""
    return _received[0] if _received else _state.get("signal")


def exit_status(exc: BaseException | None = None) -> int:
    """The exit status of a run stopped by a signal: 128 + the signal number."""
    sig = interrupted()
    if sig is None:
        sig = getattr(exc, "signum", signal.SIGINT)
    return 128 + int(sig)


def check_not_interrupted() -> None:
    """Raise :class:`Interrupted` if a signal came (even one whose exception was swallowed)."""
    if _received:
        raise Interrupted(_received[0])


def report_interrupted(status: int) -> None:
    """Say once, on stderr, that the command was interrupted."""
    if not _state["reported"]:
        _state["reported"] = True
        name = signal.Signals(status - 128).name if status > 128 else "signal"
        print(f"jaxslam: interrupted ({name}); nothing half-written was kept", file=sys.stderr)


def _handler(signum, frame):
    _received.append(signum)
    if len(_received) == 1:
        raise Interrupted(signum)


def _raise_again(frame, event, arg):
    sys.settrace(None)
    raise Interrupted(_received[0])


def _unraisable(hook_args) -> None:
    """An :class:`Interrupted` that a finaliser or a callback could not raise (JAX's garbage
    collection callback, say): no traceback, and it is raised again at the next Python call."""
    if isinstance(hook_args.exc_value, KeyboardInterrupt) and _received:
        if threading.current_thread() is threading.main_thread():
            sys.settrace(_raise_again)
        return
    _state["unraisablehook"](hook_args)


def _excepthook(exc_type, exc_value, tb) -> None:
    """An :class:`Interrupted` that C code printed and replaced (numpy's import prints the
    error it meets, then raises an ImportError of its own): no traceback; the one line comes
    from :func:`report_interrupted`."""
    if issubclass(exc_type, KeyboardInterrupt) and _received:
        return
    _state["excepthook"](exc_type, exc_value, tb)


def _remove_live() -> None:
    for p in list(_live):
        try:
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p, ignore_errors=True)
            else:
                p.unlink(missing_ok=True)
        except OSError:
            pass


def _force_exit(status: int) -> None:
    _lock.acquire(timeout=10.0)  # never between the renames of a swap; held until the end
    try:
        _remove_live()
        if not _state["reported"]:
            name = signal.Signals(status - 128).name
            os.write(2, f"jaxslam: interrupted ({name}); nothing half-written was kept\n".encode())
    finally:
        os._exit(status)


def _watch(fd: int, grace: float) -> None:
    deadline = None
    while True:
        timeout = None if deadline is None else max(0.0, deadline - time.monotonic())
        try:
            ready, _, _ = select.select([fd], [], [], timeout)
        except (OSError, ValueError):
            return
        if not ready:  # the grace period passed and the process is still here
            _force_exit(exit_status())
        try:
            data = os.read(fd, 64)
        except OSError:
            return
        if not data:  # closed: interrupt handling was switched off
            return
        for signum in data:
            if signum not in (signal.SIGINT, signal.SIGTERM):
                continue
            if deadline is not None:  # a second signal: end now
                _force_exit(exit_status())
            _state.setdefault("signal", signum)
            deadline = time.monotonic() + grace


def _start_unsignalled(thread: threading.Thread) -> None:
    """Start ``thread`` with SIGINT and SIGTERM held back: a handler that raises inside
    ``Thread.start``'s wait would break the lock it waits on (``release unlocked lock``).
    A signal that comes meanwhile is delivered as soon as the start returns."""
    if not hasattr(signal, "pthread_sigmask"):
        thread.start()
        return
    old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
    try:
        thread.start()  # the new thread inherits the mask: signals go to the main thread
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


@contextmanager
def interrupt_handling(grace: float = GRACE_S):
    """Within the block, SIGINT and SIGTERM raise :class:`Interrupted` and are guaranteed to
    end the process (see the module's docstring). A signal that was ignored when the block
    started (``nohup``, a background job) stays ignored. Only in the main thread; nested
    uses are no-ops."""
    if threading.current_thread() is not threading.main_thread() or _state["depth"]:
        yield
        return
    r, w = os.pipe()
    os.set_blocking(w, False)
    previous = {}
    try:
        old_fd = signal.set_wakeup_fd(w, warn_on_full_buffer=False)
    except (ValueError, OSError):
        os.close(r)
        os.close(w)
        yield
        return
    watcher = threading.Thread(target=_watch, args=(r, grace), daemon=True, name="jaxslam-sig")
    _state["depth"] += 1
    try:  # from here on, whatever interrupts the set-up or tear-down, the old state comes back
        _state["reported"] = False
        _state.pop("signal", None)
        _received.clear()
        _state["unraisablehook"] = sys.unraisablehook
        sys.unraisablehook = _unraisable
        _state["excepthook"] = sys.excepthook
        sys.excepthook = _excepthook
        for sig in (signal.SIGINT, signal.SIGTERM):
            if signal.getsignal(sig) is not signal.SIG_IGN:
                previous[sig] = signal.signal(sig, _handler)
        _start_unsignalled(watcher)  # after the handlers: a signal before this waits in the pipe
        yield
    finally:
        for sig, h in previous.items():
            signal.signal(sig, h)
        if sys.unraisablehook is _unraisable:
            sys.unraisablehook = _state.pop("unraisablehook")
        if sys.excepthook is _excepthook:
            sys.excepthook = _state.pop("excepthook")
        signal.set_wakeup_fd(old_fd)
        os.close(w)  # the watcher reads EOF and ends
        if watcher.is_alive():
            watcher.join(timeout=1.0)
        os.close(r)
        _state["depth"] -= 1


def run_interruptible(fn) -> int:
    """``fn()``'s exit status, run with :func:`interrupt_handling`; a signal at any point,
    the handling's own set-up included, gives one line on stderr and 128 + its number."""

    def stop(e: BaseException) -> int:
        status = exit_status(e)
        report_interrupted(status)
        return status

    try:
        with interrupt_handling():
            try:
                status = fn()
                check_not_interrupted()  # a signal whose exception was swallowed (JAX)
                return status
            except KeyboardInterrupt as e:
                return stop(e)
            except ImportError as e:  # a signal inside an import that re-raises (numpy)
                cause = _interrupt_behind(e)
                if cause is None and interrupted() is None:
                    raise
                # numpy's C import prints the interrupt and raises a fresh ImportError: the
                # chain is cut, but the handler saw the signal
                return stop(cause or e)
    except KeyboardInterrupt as e:
        return stop(e)


def _interrupt_behind(e: BaseException) -> KeyboardInterrupt | None:
    """The interrupt an exception was raised from or during (numpy's import turns one into an
    ImportError), or None."""
    seen = set()
    while e is not None and id(e) not in seen:
        if isinstance(e, KeyboardInterrupt):
            return e
        seen.add(id(e))
        e = e.__cause__ or e.__context__
    return None


# ---------------------------------------------------------------------------------------------
# printing paths


def _escape_unencodable(exc):
    """Codec error handler: a byte a file name kept as a surrogate (``os.fsdecode``) as
    ``\\xNN``, any other character that the stream cannot encode as ``\\uNNNN``."""
    if not isinstance(exc, UnicodeEncodeError):
        raise exc
    out = []
    for ch in exc.object[exc.start : exc.end]:
        c = ord(ch)
        if 0xDC80 <= c <= 0xDCFF:
            out.append(f"\\x{c - 0xDC00:02x}")
        elif c <= 0xFF:
            out.append(f"\\x{c:02x}")
        elif c <= 0xFFFF:
            out.append(f"\\u{c:04x}")
        else:
            out.append(f"\\U{c:08x}")
    return "".join(out), exc.end


codecs.register_error("jaxslam.escape", _escape_unencodable)


def safe_streams() -> None:
    """Let stdout and stderr print any path: what their encoding cannot represent (a non-UTF-8
    byte of a file name) is escaped instead of raising ``UnicodeEncodeError``."""
    for stream in (sys.stdout, sys.stderr):
        reconfigure = getattr(stream, "reconfigure", None)
        if reconfigure is not None and stream.errors in ("strict", "backslashreplace"):
            try:
                reconfigure(errors="jaxslam.escape")
            except (ValueError, OSError, TypeError):
                pass

"""Result files written all or nothing: temporaries beside their targets, renamed together.

Every `prioqp` command writes its files through one `OutputSet`:

    with output_set() as outs:
        outs.write_json(out / "hexagon.json", result)
        plotting.value_curves(result, outs.path(out / "hexagon_values.png"))
    # here every file is in place; after any exception, KeyboardInterrupt included, no
    # target was touched and no temporary is left

Each target gets a temporary ``.NAME.<random>.tmp.SUFFIX`` in its own directory (same file
system, so `os.replace` is atomic; the suffix is kept so that writers which choose a format
from the name, such as matplotlib's ``savefig``, still do). When the block ends without an
error every temporary is flushed to disk (``fsync``: a full disk fails there, while the old
files are still in place) and then renamed onto its target, with SIGINT held back during
the renames, so a run's result set is either complete or the previous one is left as it
was. Files written this way get the mode a plain ``open(path, "w")`` would give them.

`check_output_dir` is the check every command runs on ``--out`` before it computes
anything: the directory is created if missing and a probe file is written and removed.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path

__all__ = [
    "OutputSet",
    "OutputWriteError",
    "check_output_dir",
    "output_dir_problem",
    "output_set",
]


class OutputWriteError(OSError):
    """A result file could not be written; no target was replaced."""


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


class OutputSet:
    """Target files of one run, each first written to a temporary in its directory.

    Use `output_set()` (a context manager) rather than calling `commit` / `discard` by hand.
    """

    def __init__(self):
        self._temps: dict[Path, Path] = {}  # target -> temporary, in creation order
        self._done = False

    @property
    def targets(self) -> list[Path]:
        """The target paths registered so far, in the order they were registered."""
        return list(self._temps)

    def path(self, target) -> Path:
        """A fresh temporary file for `target` (created empty; it will replace `target`).

        Args:
            target: the final path. Its directory is created if missing.

        Raises:
            ValueError: the set is already committed or discarded, or `target` was
                registered before.
            OutputWriteError: the temporary cannot be created.
        """
        if self._done:
            raise ValueError("this OutputSet was already committed or discarded")
        target = Path(os.path.abspath(target))
        if target in self._temps:
            raise ValueError(f"{target} is written twice in one result set")
        try:
            target.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(
                prefix=f".{target.name}.", suffix=f".tmp{target.suffix}", dir=target.parent
            )
            os.close(fd)
        except OSError as err:
            raise OutputWriteError(f"cannot write {target}: {err}") from err
        self._temps[target] = Path(tmp)
        return Path(tmp)

    def _write(self, target, data: bytes) -> Path:
        tmp = self.path(target)
        try:
            with open(tmp, "wb") as f:
                f.write(data)
        except OSError as err:
            raise OutputWriteError(f"cannot write {Path(target)}: {err}") from err
        return Path(target)

    def write_bytes(self, target, data: bytes) -> Path:
        """Write `data` to the temporary of `target`; returns `target`."""
        return self._write(target, bytes(data))

    def write_text(self, target, text: str) -> Path:
        """Write `text` (UTF-8) to the temporary of `target`; returns `target`."""
        return self._write(target, text.encode("utf-8"))

    def write_json(self, target, obj, **dump_kwargs) -> Path:
        """Write `json.dumps(obj, **dump_kwargs)` to the temporary of `target`."""
        return self.write_text(target, json.dumps(obj, **dump_kwargs))

    def discard(self) -> None:
        """Remove every temporary; the targets are left as they were."""
        self._done = True
        for tmp in self._temps.values():
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()

    def commit(self) -> None:
        """Flush every temporary to disk, then rename all of them onto their targets.

        Raises:
            OutputWriteError: a temporary could not be flushed or a target is a directory;
                then nothing was renamed (the caller discards the temporaries).
        """
        if self._done:
            raise ValueError("this OutputSet was already committed or discarded")
        mode = 0o666 & ~_umask()
        for target, tmp in self._temps.items():
            if target.is_dir():
                raise OutputWriteError(f"cannot write {target}: it is a directory")
            try:
                os.chmod(tmp, mode)
                with open(tmp, "rb") as f:
                    os.fsync(f.fileno())
            except OSError as err:
                raise OutputWriteError(f"cannot write {target}: {err}") from err
        with _sigint_held():
            for target, tmp in self._temps.items():
                os.replace(tmp, target)
            self._done = True
        for parent in {t.parent for t in self._temps}:
            _fsync_dir(parent)


def _fsync_dir(path: Path) -> None:
    # makes the renames durable; best effort (not every file system allows it)
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        with contextlib.suppress(OSError):
            os.fsync(fd)
    finally:
        os.close(fd)


@contextlib.contextmanager
def _sigint_held() -> Iterator[None]:
    """Defer Ctrl-C until the block is over (only the main thread can own signals)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    received = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: received.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        if received and callable(previous):
            previous(signal.SIGINT, None)


@contextlib.contextmanager
def output_set(outputs: OutputSet | None = None) -> Iterator[OutputSet]:
    """A result set committed when the block ends, discarded if it raises.

    An `OSError` raised in the block (a writer that failed) comes out as an
    `OutputWriteError`; every other exception as it was.

    Args:
        outputs: an enclosing set to write into instead (its owner commits it): lets a
            library function that writes files (e.g. `save_checkpoint`) join a command's
            result set, or stand alone.
    """
    if outputs is not None:
        yield outputs
        return
    outs = OutputSet()
    try:
        yield outs
        outs.commit()
    except OutputWriteError:
        outs.discard()
        raise
    except OSError as err:
        # the block only writes (e.g. a figure to outs.path(...)): its OSErrors are
        # write failures, reported like the set's own
        outs.discard()
        raise OutputWriteError(f"writing the results failed: {err}") from err
    except BaseException:
        outs.discard()
        raise


def output_dir_problem(text: str) -> str | None:
    """What is wrong with `text` as an output directory, without touching the disk; or None.

    Catches an empty name, an existing file, and a path below a file.
    """
    if not text.strip():
        return "must name a directory, got an empty string"
    out = Path(text)
    if out.exists():
        return None if out.is_dir() else f"{text!r} exists and is not a directory"
    for parent in out.absolute().parents:
        if parent.exists():
            if not parent.is_dir():
                return f"{text!r} lies below {str(parent)!r}, which is not a directory"
            break
    return None


def check_output_dir(path, option: str = "--out") -> Path:
    """Make sure results can be written to directory `path` before any work starts.

    Creates the directory (and its parents) if missing and writes and removes a probe file.

    Args:
        path: the directory.
        option: the argument's name, for the message.

    Returns:
        `path` as a `Path`.

    Raises:
        ValueError: one line naming `option`: empty, an existing file, under a file, or
            not writable.
    """
    text = os.fspath(path)
    problem = output_dir_problem(text)
    if problem:
        raise ValueError(f"{option} {problem}")
    out = Path(text)
    try:
        out.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".prioqp-probe.", dir=out)
        os.close(fd)
        os.unlink(probe)
    except OSError as err:
        reason = err.strerror or str(err)
        raise ValueError(f"{option} {text!r} is not a writable directory ({reason})") from None
    return out

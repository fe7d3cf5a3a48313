"""Results folders: which command a folder belongs to, who is writing it now, and writes that never leave half a table.

- **Owner marker** (``.corepp-output.json``): ``corepp evaluate`` and ``corepp predict`` write tables of the same
  names (``frames.parquet``) with different contents; without a marker, ``evaluate --out`` a predict output
  replaced predict's table, and the viewer evaluated into a predict output whose ``predict.json`` was damaged.
  Each command claims its folder (:func:`claim`); another command, or the viewer's background evaluation
  (:func:`owner_problem`), is refused with one line. A damaged marker is refused, never overwritten: nobody
  can tell whose results the folder holds. Folders written before the marker existed are recognised by the
  files only one command writes (:data:`SIGNATURES`).
- **Lock** (``.corepp.lock``, :func:`locked`): two runs writing one folder at once mixed their rows (two
  settings in one table, or duplicate rows). The lock is an advisory ``flock`` held while a command writes,
  so the kernel drops it when the process dies however it dies; the file names the holder (pid, command
  line, start) for the refusal message. A lock file naming a process that is gone is taken over with a
  warning. The file is emptied, never deleted, on release (deleting a lock file lets two processes lock two
  different files).
- **Atomic writes** (:func:`write_atomic`): a table is written to a temporary name and renamed, so a full disk
  or a kill leaves the last good table, and the error names the file being written.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import logging
import os
import socket
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

from corepp.errors import CoreppError

__all__ = [
    "MARKER", "LOCK", "SIGNATURES", "owner_problem", "refuse_foreign", "claim", "locked", "write_atomic",
    "write_text_atomic",
]

log = logging.getLogger(__name__)

MARKER = ".corepp-output.json"
LOCK = ".corepp.lock"
_KIND = "corepp-output"
# Files only one command writes: how a folder from before the marker is recognised.
SIGNATURES: dict[str, tuple[str, ...]] = {
    "evaluate": ("rows.jsonl", "summary.md"),
    "predict": ("predict.json", "shards"),
}


def _owner(out_dir: Path) -> tuple[str | None, str]:
    """``(command, problem)``: the command a folder belongs to (None = nobody yet), or why that cannot be told."""
    marker = out_dir / MARKER
    if marker.exists() or marker.is_symlink():
        try:
            doc = json.loads(marker.read_text())
        except (OSError, ValueError) as err:
            return None, f"{marker} is damaged ({type(err).__name__}: {err})"
        command = doc.get("command") if isinstance(doc, dict) and doc.get("kind") == _KIND else None
        if command not in SIGNATURES:
            return None, f"{marker} is damaged (not a corepp output marker: {str(doc)[:80]!r})"
        return str(command), ""
    found = [cmd for cmd, names in SIGNATURES.items() if any((out_dir / n).exists() for n in names)]
    if len(found) > 1:
        return None, f"{out_dir} holds files of both {' and '.join(found)}"
    return (found[0] if found else None), ""


def owner_problem(out_dir: str | Path, command: str) -> str:
    """Why ``command`` must not write into ``out_dir`` (another command's results, a damaged marker), or ""."""
    out_dir = Path(out_dir)
    if not out_dir.is_dir():
        return ""
    owner, problem = _owner(out_dir)
    if problem:
        return (f"{problem}: cannot tell whose results are in it, so corepp {command} will not write there; "
                "use another --out")
    if owner is not None and owner != command:
        return (f"{out_dir} holds the results of corepp {owner}; corepp {command} will not replace them: "
                "use another --out")
    return ""


def refuse_foreign(out_dir: str | Path, command: str) -> None:
    """Raise :func:`owner_problem`'s line when ``command`` must not write into ``out_dir``: before any model
    loads (evaluate, predict) and again when the folder is claimed."""
    problem = owner_problem(out_dir, command)
    if problem:
        raise CoreppError(problem)


def claim(out_dir: str | Path, command: str) -> None:
    """Mark ``out_dir`` (an existing folder) as ``command``'s; raise when it is another's or its marker is damaged."""
    out_dir = Path(out_dir)
    refuse_foreign(out_dir, command)
    if not (out_dir / MARKER).exists():
        doc = {"kind": _KIND, "version": 1, "command": command}
        write_text_atomic(out_dir / MARKER, json.dumps(doc) + "\n")


def _holder_text() -> str:
    argv = " ".join(Path(sys.argv[0]).name if i == 0 else a for i, a in enumerate(sys.argv)) if sys.argv else "?"
    return json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "command": argv[:300],
                       "since": time.strftime("%Y-%m-%d %H:%M:%S")})


def _describe(text: str) -> tuple[int | None, str]:
    """The pid and a description of the holder named in a lock file's text."""
    try:
        doc = json.loads(text)
        pid = int(doc["pid"])
        return pid, f"pid {pid} on {doc.get('host', '?')}: {doc.get('command', '?')}, since {doc.get('since', '?')}"
    except (ValueError, KeyError, TypeError):
        return None, "a process that left no readable details"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


@contextlib.contextmanager
def locked(out_dir: str | Path, command: str) -> Iterator[None]:
    """Hold ``out_dir``'s lock while the body writes it (``out_dir`` must exist).

    Raises:
        CoreppError: Another process holds the lock (the message names its pid and command line), or the
            lock file cannot be written.
    """
    path = Path(out_dir) / LOCK
    try:
        fh = path.open("a+")
    except OSError as err:
        raise CoreppError(f"cannot create the lock file ({err.strerror or err})", path=path) from err
    with fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            fh.seek(0)
            _, who = _describe(fh.read())
            raise CoreppError(f"is being written by another run ({who}); corepp {command} will not write into it "
                              "at the same time: wait for that run to end, or use another --out",
                              path=out_dir) from None
        try:
            fh.seek(0)
            left = fh.read().strip()
            if left:
                pid, who = _describe(left)
                state = "no longer running" if pid is None or not _alive(pid) else "not holding it any more"
                log.warning("%s: taking over a lock left by %s (%s)", path, who, state)
            fh.seek(0)
            fh.truncate()
            fh.write(_holder_text())
            fh.flush()
        except OSError as err:
            raise CoreppError(f"cannot write the lock file ({err.strerror or err})", path=path) from err
        try:
            yield
        finally:
            with contextlib.suppress(OSError):
                fh.seek(0)
                fh.truncate()
            fcntl.flock(fh, fcntl.LOCK_UN)


def write_atomic(path: str | Path, write: Callable[[Path], object]) -> None:
    """``write(tmp)`` then rename onto ``path``: readers and reruns see the old file or the whole new one.

    Raises:
        CoreppError: The write failed (a full disk, a read-only folder), naming ``path``; the old file is kept.
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        write(tmp)
        os.replace(tmp, path)
    except OSError as err:
        kept = "; the previous one is kept" if path.exists() else ""
        raise CoreppError(f"cannot write ({err.strerror or err}){kept}", path=path) from err
    finally:
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)


def write_text_atomic(path: str | Path, text: str) -> None:
    """:func:`write_atomic` of a text file."""
    write_atomic(path, lambda p: p.write_text(text))

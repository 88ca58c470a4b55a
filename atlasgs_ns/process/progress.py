"""Progress bars around long pycolmap calls.

pycolmap releases the GIL while it works, so the call runs in a worker thread and the bar follows a
count that grows as it goes (rows of its SQLite database, files written), polled from this thread.
"""

from __future__ import annotations

import subprocess
import sys
import threading
from pathlib import Path
from typing import Callable, TypeVar

from tqdm.auto import tqdm

T = TypeVar("T")


def make_progress(enabled: bool) -> Callable:
    """tqdm with the bars switched off when `enabled` is False (same call signature)."""

    def progress(*args, **kwargs):
        kwargs.setdefault("disable", not enabled)
        kwargs.setdefault("leave", False)
        return tqdm(*args, **kwargs)

    return progress


_COUNT_ROWS = ("import sqlite3, sys\n"
               "with sqlite3.connect(f'file:{sys.argv[1]}?mode=ro', uri=True, timeout=0.2) as c:\n"
               "    print(c.execute(f'SELECT COUNT(*) FROM {sys.argv[2]}').fetchone()[0])\n")


def count_rows(database: Path, table: str) -> int:
    """Rows of `table` in a COLMAP database that pycolmap is writing in this process (0 while it is not
    readable), counted by a child process: Python's sqlite3 and pycolmap's SQLite are two copies of the
    library, and a connection of one opened and closed in the process where the other writes drops the other's
    file locks (SQLite's "multiple copies" hazard); read that way, the growing database once crashed a test run
    with SIGBUS."""
    try:
        done = subprocess.run([sys.executable, "-S", "-c", _COUNT_ROWS, str(database), table],
                              capture_output=True, text=True, timeout=10)
        return int(done.stdout) if done.returncode == 0 else 0
    except (subprocess.TimeoutExpired, ValueError, OSError):
        return 0


def run_with_progress(work: Callable[[], T], count: Callable[[], int], total: int, desc: str, unit: str,
                      progress: Callable, poll_s: float = 0.5) -> T:
    """Runs `work()` in a thread, updating a bar of `total` from `count()` until it returns; re-raises its error."""
    result: dict = {}

    def target() -> None:
        try:
            result["value"] = work()
        except BaseException as err:  # handed back to the caller's thread
            result["error"] = err

    thread = threading.Thread(target=target, daemon=True)
    with progress(total=total, desc=desc, unit=unit) as bar:
        thread.start()
        done = 0
        while thread.is_alive():
            thread.join(poll_s)
            now = min(count(), total)
            if now > done:
                bar.update(now - done)
                done = now
        bar.update(total - done)
    if "error" in result:
        raise result["error"]
    return result.get("value")  # type: ignore[return-value]


def count_files(folder: Path, pattern: str = "*") -> Callable[[], int]:
    return lambda: sum(1 for _ in Path(folder).rglob(pattern)) if Path(folder).is_dir() else 0

"""Bad input reaches the user as one line, `PROGRAM: error: MESSAGE`, exit status 2, no traceback.

The messages of the errors caught here name the file and the problem (SceneDataError, RunConfigError, ...),
so a traceback adds nothing for a user; set ATLASGS_DEBUG=1 to get it anyway.
"""

from __future__ import annotations

import contextlib
import os
import sys
from typing import Iterator, Tuple, Type

DEBUG_ENV = "ATLASGS_DEBUG"


def debug_requested() -> bool:
    return os.environ.get(DEBUG_ENV, "").strip() not in ("", "0")


@contextlib.contextmanager
def exit_on_user_error(program: str, errors: Tuple[Type[BaseException], ...]) -> Iterator[None]:
    """Turns `errors` raised inside the block into `program: error: message` on stderr and SystemExit(2)."""
    try:
        yield
    except errors as err:
        if debug_requested():
            raise
        print(f"{program}: error: {err}", file=sys.stderr)
        print(f"{program}: (set {DEBUG_ENV}=1 for the traceback)", file=sys.stderr)
        raise SystemExit(2) from None

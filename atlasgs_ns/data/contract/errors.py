"""The contract's error and warning types."""

from __future__ import annotations

from pathlib import Path
from typing import Optional


class SceneDataError(ValueError):
    """A scene file breaks the contract. The message always starts with the offending path.

    `SceneDataError(path, problem)` formats "path: problem"; `SceneDataError(message)` keeps the message
    as is (for callers that format it themselves).
    """

    def __init__(self, path_or_message, problem: Optional[str] = None):
        if problem is None:
            self.path: Optional[Path] = None
            self.problem = str(path_or_message)
            super().__init__(str(path_or_message))
        else:
            self.path = Path(path_or_message)
            self.problem = problem
            super().__init__(f"{path_or_message}: {problem}")


class SceneDataWarning(UserWarning):
    """An optional part of the scene is missing; the matching loss is switched off."""


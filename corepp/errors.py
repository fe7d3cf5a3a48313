"""The one exception type of corepp.

Every bad input the library can meet (a missing or corrupt file, a dataset in the wrong layout, an empty
mask, NaNs, a manifest that does not match its weights) is raised as :class:`CoreppError`, naming the file
(when there is one) and the problem. Batch jobs catch exactly this type, record ``str(err)`` in the result
row and carry on; anything else is a bug and is allowed to propagate.
"""

from __future__ import annotations

from pathlib import Path


class CoreppError(Exception):
    """A clear, user-facing error: what went wrong and, when known, in which file.

    Args:
        message: What is wrong, phrased for the user ("depth image is 640x480, rgb is 1280x720").
        path: The file or folder the problem is in; it is prefixed to the message.
    """

    def __init__(self, message: str, *, path: str | Path | None = None) -> None:
        self.path = Path(path) if path is not None else None
        self.problem = message
        super().__init__(f"{self.path}: {message}" if self.path is not None else message)

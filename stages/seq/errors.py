"""The one error type for a bad input sequence."""

from __future__ import annotations

import os
from pathlib import Path


class SequenceError(ValueError):
    """A sequence (directory or recording) that breaks the input contract.

    The message names the offending file and what is wrong with it, e.g.
    ``seq/depth/000003.png: is 8-bit, expected 16-bit single-channel PNG``.
    """

    def __init__(self, path: str | os.PathLike, problem: str) -> None:
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")

    def __reduce__(self):  # keep it picklable across worker processes
        return (type(self), (str(self.path), self.problem))

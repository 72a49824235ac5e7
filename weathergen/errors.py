"""The error for one bad input file, shared by the dataset adapters and the readers under them.

A leaf module (it imports nothing from weathergen), so that :mod:`weathergen.imageio` and
:mod:`weathergen.depth` can raise it without importing :mod:`weathergen.datasets`, which uses
them.
"""

from __future__ import annotations


class DatasetError(RuntimeError):
    """A problem with one input file; the message names the file and the problem."""

    def __init__(self, path: str, problem: str):
        super().__init__(f"{path}: {problem}")
        self.path = str(path)
        self.problem = problem

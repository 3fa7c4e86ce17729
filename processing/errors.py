"""The processing room's errors, one tree: everything processing raises on purpose is a ``ProcessingError``.

Bad arguments stay ``ValueError``. Stage-specific errors (``SfmError``, ``GeoError``, ``StocksError``...)
live beside their stage and derive from ``StageError``; the ones used across modules are here.
"""

from __future__ import annotations


class ProcessingError(Exception):
    """Root of the processing errors."""


class StageError(ProcessingError):
    """Base of the processing stages' errors: a stage could not produce its output."""


class MissingInput(StageError):
    """A stage's input (an earlier stage's output, or a file of the acquisition) is absent or unreadable."""


class DetectError(ProcessingError):
    """Base of the detection stage's errors."""


class RegistrationError(ProcessingError):
    """Input that cannot be registered (the message says why)."""


class PlyError(ProcessingError):
    """A file that is not a PLY point cloud we can read (the message says what and where)."""

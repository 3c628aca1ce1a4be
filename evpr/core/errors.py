"""The project's exceptions. Every error a user can cause derives from :class:`EvprError`.

The CLI prints an ``EvprError`` as one line (no traceback) and exits with status 2; the service
maps them to 4xx responses.
"""

from __future__ import annotations


class EvprError(Exception):
    """Base class of every error caused by bad input (files, arguments, requests)."""


class EventFormatError(EvprError):
    """An event file or chunk is truncated, empty, garbage, or of an unknown format."""


class EventValidationError(EvprError):
    """Events are outside the sensor, unsorted, or otherwise not canonical."""


class EmptyWindowError(EvprError):
    """A time window holds no events (or none survive denoising): no frame can be built."""


class DatasetError(EvprError):
    """A dataset directory does not follow ``docs/dataset-format.md``."""


class ModelError(EvprError):
    """A checkpoint or model directory is missing, corrupt, or inconsistent."""


class IndexDirError(EvprError):
    """An index directory is missing, corrupt, or does not match the models."""


def is_int_at_least(value: object, lo: int) -> bool:
    """True for a plain integer (not a bool) ``>= lo``: the test behind the "must be an
    integer >= N" errors of the CLIs and stage functions."""
    return isinstance(value, int) and not isinstance(value, bool) and value >= lo

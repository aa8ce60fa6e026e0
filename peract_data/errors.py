"""Exceptions shared by every stage.

``ArtifactError`` is what users see: a one-line message that names the problem and the fix. The
CLI turns it into ``Error: <message>`` and a non-zero exit, without a traceback.

``DemoFailure`` is what a demo recorder raises when one attempt at a demonstration fails in an
expected way (no IK solution, planning failed, the task's success check did not pass, ...). The
``generate`` stage catches it, counts it and retries the episode with the next attempt's seed.
Any other exception from a recorder is treated as a bug and stops the run.
"""
from __future__ import annotations

from typing import Any


class ArtifactError(ValueError):
    """A user-facing problem with an artifact, a configuration or an output path."""


class TaskCodeError(ArtifactError):
    """A user's task module raised while recording: no demo of it can be kept (the code must change)."""


class DemoFailure(RuntimeError):
    """One demonstration attempt failed in an expected, retryable way."""

    def __init__(self, message: str, reason: str = "unknown"):
        super().__init__(message)
        self.reason = reason
        """A short machine-readable cause, e.g. ``ik_unreachable``, ``plan_failed``, ``task_failed``."""


class MotionError(DemoFailure):
    """The executor could not reach a target pose (``reason``: ``ik_unreachable`` or ``plan_failed``)."""


def option_int(value: Any, option: str, minimum: int | None = None, maximum: int | None = None) -> int:
    """``value`` as an int (bools and non-integers refused), at least ``minimum`` and at most
    ``maximum`` if given; ArtifactError naming ``option`` otherwise."""
    if isinstance(value, bool) or not hasattr(value, "__index__"):
        raise ArtifactError(f"{option} must be an integer, got {value!r}")
    value = int(value)
    if minimum is not None and value < minimum:
        raise ArtifactError(f"{option} must be >= {minimum}, got {value}")
    if maximum is not None and value > maximum:
        raise ArtifactError(f"{option} must be <= {maximum}, got {value}")
    return value


SEED_MAX = 2**63 - 1
"""The largest seed every generator takes (torch's and numpy's seeds are 64-bit)."""

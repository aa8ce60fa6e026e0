"""Validation shared by the stage configs: one-line ArtifactErrors that name the option."""
from __future__ import annotations

from typing import Any

from peract_data.errors import ArtifactError


def option_int(value: Any, option: str, minimum: int | None = None) -> int:
    """``value`` as an int (bools and non-integers refused), at least ``minimum`` if given."""
    if isinstance(value, bool) or not hasattr(value, "__index__"):
        raise ArtifactError(f"{option} must be an integer, got {value!r}")
    value = int(value)
    if minimum is not None and value < minimum:
        raise ArtifactError(f"{option} must be >= {minimum}, got {value}")
    return value

"""Settings checks shared by the course's configuration dataclasses.

A run that starts with ``steps=0`` or ``batch_size=0`` fails minutes later, deep inside a loop, with an
error that does not name the setting; a ``__post_init__`` that refuses it names it at once. Many configs
refuse the same way, so the check is written once, here.
"""

from __future__ import annotations

from collections.abc import Iterable


def require_at_least(settings: object, names: Iterable[str], minimum: int = 1) -> None:
    """Raise ``ValueError`` naming the first of ``settings``' attributes ``names`` below ``minimum``."""
    for name in names:
        value = getattr(settings, name)
        if value < minimum:
            raise ValueError(f"{name} must be at least {minimum}, got {value}.")

"""The error a profile or an effect table raises when it is invalid (shared by :mod:`.profile` and
:mod:`.effects`, which validate the two halves of a profile's TOML)."""
from __future__ import annotations

__all__ = ["ProfileError"]


class ProfileError(ValueError):
    """A profile is missing a field, has a wrong type, or is physically inconsistent."""

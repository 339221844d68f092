"""The one form of every refusal in envs: `name=value is invalid; allowed: ...`."""

from __future__ import annotations


def invalid(name: str, value, allowed: str) -> ValueError:
    """The ValueError for a refused value (raise it): names the value and what is allowed."""
    return ValueError(f"{name}={value!r} is invalid; allowed: {allowed}")

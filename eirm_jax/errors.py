"""The one form of every refusal in eirm_jax: `name=value is invalid; allowed: ...`.

Dependency-free, so the integrity library can use it without loading the environments."""

from __future__ import annotations


def invalid(name: str, value, allowed: str) -> ValueError:
    """The ValueError for a refused value (raise it): names the value and what is allowed."""
    return ValueError(f"{name}={value!r} is invalid; allowed: {allowed}")

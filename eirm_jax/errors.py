"""The one form of every refusal in eirm_jax: `name=value is invalid; allowed: ...`.

Dependency-free, so the integrity library can use it without loading the environments."""

from __future__ import annotations


def invalid(name: str, value, allowed: str) -> ValueError:
    """The ValueError for a refused value (raise it): names the value and what is allowed."""
    return ValueError(f"{name}={value!r} is invalid; allowed: {allowed}")


def names(name: str, value, allowed) -> list:
    """The names of the comma-separated `value` (of the flag `name`), at least one, each one
    of `allowed`; otherwise the ValueError of `invalid`, which lists `allowed`."""
    allowed = tuple(allowed)
    got = [v for v in str(value).split(",") if v]
    if not got or any(v not in allowed for v in got):
        raise invalid(name, value, f"comma-separated names from {', '.join(allowed)}")
    return got


def names_type(name: str, allowed):
    """`names` as an argparse `type=`: a refused value exits with that one-line message."""
    import argparse

    def parse(value: str) -> list:
        try:
            return names(name, value, allowed)
        except ValueError as e:
            raise argparse.ArgumentTypeError(str(e)) from None

    return parse

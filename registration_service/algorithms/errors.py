"""The one exception the registration algorithms raise for input they cannot use."""

from __future__ import annotations


class RegistrationInputError(ValueError):
    """Degenerate or malformed input; the message says which points and what is wrong."""

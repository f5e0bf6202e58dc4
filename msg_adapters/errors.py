"""The one error type of msg_adapters."""

from __future__ import annotations

__all__ = ["AdapterError"]


class AdapterError(ValueError):
    """A ROS message that cannot be converted: wrong encoding, inconsistent sizes, bad values.

    The message names the field that was wrong and what a publisher should send instead.
    """

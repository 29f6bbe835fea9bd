"""The two typed errors of the project: a bad message on the wire, and a bad configuration value."""

from __future__ import annotations


class MessageValidationError(ValueError):
    """A ROS message that does not satisfy the wire contract.

    The text always says what was wrong and what was expected, e.g.
    ``frame on /rm/w0/frame: encoding 'rgb8' but expected 'mono8' (colors=1)``.
    Nodes that receive one log it and keep running.
    """


class ConfigError(ValueError):
    """A configuration value that is invalid; the text names the field, the value and the valid choices."""

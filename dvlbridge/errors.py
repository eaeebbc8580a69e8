"""The one exception family of dvlbridge.

Foreign exceptions (OSError from a port, onnxruntime failures, TOML errors)
are wrapped into these with ``raise ... from err`` at the module boundary, so
callers handle one family.
"""


class DvlBridgeError(Exception):
    """Base class of every error dvlbridge raises on purpose."""


class ConfigError(DvlBridgeError):
    """Invalid configuration. ``problems`` lists every problem found in one pass."""

    def __init__(self, problems: list[str]) -> None:
        self.problems = list(problems)
        super().__init__("invalid configuration:\n" + "\n".join(f"  - {p}" for p in problems))


class EncodeError(DvlBridgeError):
    """A frame cannot be encoded (a field out of the range PD0 can carry)."""


class ModelError(DvlBridgeError):
    """A model file is missing, corrupt, or does not match its manifest."""


class TransportError(DvlBridgeError):
    """A port or socket failed."""

"""Exceptions raised by the Dragonfly core; every message names the culprit."""


class DragonflyError(ValueError):
    """Base class of every error Dragonfly raises on bad input."""


class DragonflyValidationError(DragonflyError):
    """Data that breaks a rule of the core's data model (skeleton, track, take, geometry)."""


class DragonflyFormatError(DragonflyError):
    """A file that cannot be read: names the section (or line) and the byte offset."""


class DragonflyEditError(DragonflyError):
    """An editor operation refused because it would break an invariant or got invalid input."""

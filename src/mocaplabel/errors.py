"""The one exception tree of mocaplabel.

Every public API raises only these (chained with ``from`` to the underlying cause), so callers
can catch :class:`MocapLabelError` and know the error came from us with a readable message.
"""

from __future__ import annotations


class MocapLabelError(Exception):
    """Base class of every error mocaplabel raises on purpose."""


class FileFormatError(MocapLabelError):
    """A recording or model file is damaged, unsupported or inconsistent.

    The message always names the file and what is wrong with it.
    """

    def __init__(self, path: object, problem: str) -> None:
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


class InputError(MocapLabelError):
    """A caller passed data of the wrong shape, type or range (the caller's fault)."""


class ConfigError(MocapLabelError):
    """A configuration value or command-line option is invalid."""


class TrainingError(MocapLabelError):
    """The training window cannot produce usable subject models (e.g. a bad clustering)."""


class LabelingError(MocapLabelError):
    """The labeler was used out of order (e.g. labeling before it was started)."""

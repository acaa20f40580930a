"""Named labelers, so evaluations and the command line can pick them by name.

Adding a labeler is one line in :data:`LABELERS`: a name and a zero-argument factory. Factories
made with :func:`lazy` import their module only when called, so this table stays cheap to import
and never creates import cycles.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable

from mocaplabel.core.baseline import ClosestPointLabeler
from mocaplabel.core.types import Labeler
from mocaplabel.errors import ConfigError

#: Name of the closest-point baseline (the paper's comparison; always available).
BASELINE = "closest-point"
#: Name of the online labeler (Yu, Li & Deng 2007), the best one once it is registered.
ONLINE = "online"


def lazy(module: str, attr: str) -> Callable[[], Labeler]:
    """A factory that imports ``module`` and calls ``module.attr()`` when the labeler is made."""

    def factory() -> Labeler:
        cls: Callable[[], Labeler] = getattr(importlib.import_module(module), attr)
        return cls()

    factory.__name__ = f"make_{attr}"
    factory.__qualname__ = factory.__name__
    return factory


#: Every registered labeler: name → zero-argument factory.
LABELERS: dict[str, Callable[[], Labeler]] = {
    BASELINE: ClosestPointLabeler,
    ONLINE: lazy("mocaplabel.core.online", "OnlineLabeler"),
    "online-displacement": lazy("mocaplabel.core.online", "displacement_labeler"),
}


def labeler_names() -> tuple[str, ...]:
    """Registered labeler names, in registration order."""
    return tuple(LABELERS)


def best_labeler_name() -> str:
    """The online labeler if it is registered, else the closest-point baseline."""
    return ONLINE if ONLINE in LABELERS else BASELINE


def make_labeler(name: str) -> Labeler:
    """A fresh labeler by registered name; :class:`ConfigError` naming the valid ones if unknown."""
    try:
        factory = LABELERS[name]
    except KeyError:
        valid = ", ".join(LABELERS)
        raise ConfigError(f"unknown labeler {name!r}; choose from: {valid}") from None
    return factory()

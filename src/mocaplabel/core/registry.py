"""Named labelers, so evaluations and the command line can pick them by name.

Adding a labeler is one line in :data:`LABELERS`: a name and a factory that takes no positional
argument. A labeler with optional per-frame steps lists them in ``optional_steps`` and its
factory takes ``without=`` (names of steps to switch off, for ablations). Factories made with
:func:`lazy` import their module only when called, so this table stays cheap to import and never
creates import cycles.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Sequence
from typing import Any

from mocaplabel.core.baseline import ClosestPointLabeler
from mocaplabel.core.types import Labeler
from mocaplabel.errors import ConfigError

#: Name of the closest-point baseline (the paper's comparison; always available).
BASELINE = "closest-point"
#: Name of the online labeler (Yu, Li & Deng 2007), the best one once it is registered.
ONLINE = "online"
#: The labeler the live demo runs: the second one (``online-v2``), which keeps up with a realtime
#: stream of several people where the first skips about a fifth of a 5-person 120 Hz stream.
DEMO = "online-v2"


def lazy(module: str, attr: str, **fixed: Any) -> Callable[..., Labeler]:
    """A factory that imports ``module`` and calls ``module.attr(**fixed, **kwargs)`` when the
    labeler is made."""

    def factory(**kwargs: Any) -> Labeler:
        cls: Callable[..., Labeler] = getattr(importlib.import_module(module), attr)
        return cls(**fixed, **kwargs)

    factory.__name__ = f"make_{attr}"
    factory.__qualname__ = factory.__name__
    return factory


#: Every registered labeler: name → zero-argument factory.
LABELERS: dict[str, Callable[..., Labeler]] = {
    BASELINE: ClosestPointLabeler,
    ONLINE: lazy("mocaplabel.core.online", "OnlineLabeler"),
    "online-v2": lazy("mocaplabel.core.labeler", "Labeler", name="online-v2"),
    "online-displacement": lazy("mocaplabel.core.online", "displacement_labeler"),
}


def labeler_names() -> tuple[str, ...]:
    """Registered labeler names, in registration order."""
    return tuple(LABELERS)


def best_labeler_name() -> str:
    """The online labeler if it is registered, else the closest-point baseline."""
    return ONLINE if ONLINE in LABELERS else BASELINE


def demo_labeler_name() -> str:
    """:data:`DEMO` if it is registered, else the best labeler."""
    return DEMO if DEMO in LABELERS else best_labeler_name()


def make_labeler(name: str, *, without: Sequence[str] = ()) -> Labeler:
    """A fresh labeler by registered name, with the optional steps ``without`` switched off;
    :class:`ConfigError` naming the valid names if the labeler or a step is unknown."""
    try:
        factory = LABELERS[name]
    except KeyError:
        valid = ", ".join(LABELERS)
        raise ConfigError(f"unknown labeler {name!r}; choose from: {valid}") from None
    if not without:
        return factory()
    steps = labeler_steps(name)
    unknown = [s for s in without if s not in steps]
    if unknown:
        listed = f"its steps: {', '.join(steps)}" if steps else "it has no optional steps"
        raise ConfigError(f"labeler {name!r} has no step {unknown[0]!r}; {listed}")
    return factory(without=tuple(without))


def labeler_steps(name: str) -> tuple[str, ...]:
    """The optional per-frame steps of a registered labeler (``without=`` may name them)."""
    return tuple(getattr(make_labeler(name), "optional_steps", ()))

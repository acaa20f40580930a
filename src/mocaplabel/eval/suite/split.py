"""The suite's fixed split of the shared recordings into a tuning half and a test half.

The split lives in ``split.toml`` beside this module (committed, never drawn at run time): each
group of recordings (a recording with its other takes) sits in one half only. Defaults are
chosen on the tuning half; reported numbers come from the test half.
"""

from __future__ import annotations

import tomllib
from collections.abc import Iterable
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from mocaplabel.errors import ConfigError

#: The two halves, and the name of both together.
TUNE, TEST, ALL = "tune", "test", "all"
HALVES = (TUNE, TEST)
#: Files the suite reads as recordings.
RECORDING_SUFFIXES = (".c3d", ".trc")


@dataclass(frozen=True)
class Group:
    """Recordings that go to one half together; ``takes``: one performer, one marker set."""

    half: str
    recordings: tuple[str, ...]
    takes: bool = False
    why: str = ""


@dataclass(frozen=True)
class Split:
    """The groups of the split, in file order."""

    groups: tuple[Group, ...]

    def __post_init__(self) -> None:
        seen: set[str] = set()
        for g in self.groups:
            if g.half not in HALVES:
                raise ConfigError(f"split: half {g.half!r} is not one of {', '.join(HALVES)}")
            if not g.recordings:
                raise ConfigError("split: a group lists no recording")
            if g.takes and len(g.recordings) < 2:
                raise ConfigError(f"split: {g.recordings[0]} is marked takes but is alone")
            for name in g.recordings:
                if name in seen:
                    raise ConfigError(f"split: {name} is listed twice")
                seen.add(name)

    def recordings(self, half: str = ALL) -> tuple[str, ...]:
        """The recordings of ``half`` (``"all"``: both), in file order."""
        check_half(half)
        return tuple(r for g in self.groups if half in (ALL, g.half) for r in g.recordings)

    def group_of(self, recording: str) -> Group:
        for g in self.groups:
            if recording in g.recordings:
                return g
        raise ConfigError(f"{recording} is in no group of the split")

    def half_of(self, recording: str) -> str:
        return self.group_of(recording).half

    def other_take(self, recording: str) -> str | None:
        """Another take of the same performer and marker set, if the split names one."""
        g = self.group_of(recording)
        if not g.takes:
            return None
        return next(r for r in g.recordings if r != recording)

    def performer(self, recording: str) -> str:
        """A key shared by the takes of one performer (the recording itself otherwise)."""
        g = self.group_of(recording)
        return g.recordings[0] if g.takes else recording

    def check(self, found: Iterable[str], folder: Path) -> None:
        """Raise :class:`ConfigError` unless ``found`` (the labeled recordings of ``folder``)
        are exactly the split's recordings."""
        found = set(found)
        listed = set(self.recordings())
        missing = sorted(listed - found)
        extra = sorted(found - listed)
        if missing:
            raise ConfigError(
                f"the suite's split names {len(missing)} recording(s) not found in {folder}: "
                f"{', '.join(missing)}"
            )
        if extra:
            raise ConfigError(
                f"{len(extra)} labeled recording(s) in {folder} are in no half of the suite's "
                f"split: {', '.join(extra)}; add each to a group of "
                "src/mocaplabel/eval/suite/split.toml (with its other takes, in one half)"
            )


def check_half(half: str) -> str:
    if half not in (*HALVES, ALL):
        raise ConfigError(f"unknown split {half!r}; choose from: {', '.join((*HALVES, ALL))}")
    return half


def _group(raw: Any, k: int) -> Group:
    if not isinstance(raw, dict):
        raise ConfigError(f"split: group {k + 1} is not a table")
    unknown = set(raw) - {"half", "recordings", "takes", "why"}
    if unknown:
        raise ConfigError(f"split: group {k + 1} has unknown keys {', '.join(sorted(unknown))}")
    recordings = raw.get("recordings")
    if not isinstance(recordings, list) or not all(isinstance(r, str) for r in recordings):
        raise ConfigError(f"split: group {k + 1} needs a list of recording file names")
    takes = raw.get("takes", False)
    if not isinstance(takes, bool):
        raise ConfigError(f"split: group {k + 1}: takes must be true or false")
    return Group(
        half=str(raw.get("half", "")),
        recordings=tuple(recordings),
        takes=takes,
        why=str(raw.get("why", "")),
    )


def load_split(path: Path | None = None) -> Split:
    """The split from ``path`` (default: the committed ``split.toml``)."""
    try:
        if path is None:
            text = resources.files(__package__).joinpath("split.toml").read_text()
        else:
            text = Path(path).read_text()
        data = tomllib.loads(text)
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"cannot read the suite's split {path or 'split.toml'}: {exc}") from exc
    groups = data.get("group")
    if not isinstance(groups, list) or not groups:
        raise ConfigError("split: no [[group]] tables")
    return Split(tuple(_group(g, k) for k, g in enumerate(groups)))

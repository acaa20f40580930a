"""Typed labeled frames as a subscriber receives them: numpy arrays, marker names, latencies."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import numpy.typing as npt

from mocaplabel.protocol.messages import (
    FLAG_MEASURED,
    FLAG_RECOVERED,
    LabeledFrame,
    SubjectInfo,
)

F32 = npt.NDArray[np.float32]
I32 = npt.NDArray[np.int32]
U8 = npt.NDArray[np.uint8]


@dataclass(frozen=True, eq=False)
class SubjectResult:
    """One subject of a labeled frame; M = its number of markers (order of ``markers``).

    ``positions`` (M, 3) float32 in the session's units, NaN where occluded and not recovered;
    ``flags`` (M,) NatNet bits (0x01 occluded, 0x02 measured, 0x04 recovered, 0x08 has model);
    ``point_index`` (M,) index into the frame's input points, -1 if none; ``confidence`` (M,)
    in [0, 1].
    """

    name: str
    markers: tuple[str, ...]
    positions: F32
    flags: U8
    point_index: I32
    confidence: F32

    @property
    def labels(self) -> tuple[str, ...]:
        """``Subject:Marker`` of each marker."""
        return tuple(f"{self.name}:{m}" for m in self.markers)

    @property
    def measured(self) -> npt.NDArray[np.bool_]:
        """(M,) markers seen in this frame (a point was labeled with them)."""
        return (self.flags & FLAG_MEASURED) != 0

    @property
    def recovered(self) -> npt.NDArray[np.bool_]:
        """(M,) markers estimated by the model (not seen)."""
        return (self.flags & FLAG_RECOVERED) != 0

    @property
    def visible(self) -> npt.NDArray[np.bool_]:
        """(M,) markers with a position (measured or recovered)."""
        return np.all(np.isfinite(self.positions), axis=1)

    def position(self, marker: str) -> F32:
        """The (3,) position of ``marker`` (NaN when occluded); KeyError if it has no such one."""
        try:
            return self.positions[self.markers.index(marker)]
        except ValueError:
            raise KeyError(f"subject {self.name!r} has no marker {marker!r}") from None


@dataclass(frozen=True, eq=False)
class LabeledResult:
    """A labeled frame of a session, as received by a subscriber.

    Times are microseconds: ``source_time_us`` the capture system's (-1 = unknown),
    ``receive_time_us`` / ``publish_time_us`` the server's wall clock (since the Unix epoch),
    ``arrival_time_us`` this client's wall clock when the frame arrived. ``unlabeled`` (U, 3)
    float32 points no marker took, ``unlabeled_ids`` (U,) their stable track ids,
    ``unlabeled_index`` (U,) their indices into the input frame's points. ``skipped``: frames
    the server dropped (realtime mode) since the previous one. ``message`` is the protocol
    message itself.
    """

    session: str
    seq: int
    source_frame: int
    source_time_us: int
    receive_time_us: int
    publish_time_us: int
    arrival_time_us: int
    skipped: int
    subjects: tuple[SubjectResult, ...]
    unlabeled: F32
    unlabeled_ids: I32
    unlabeled_index: I32
    message: LabeledFrame

    @staticmethod
    def from_message(
        frame: LabeledFrame, subjects: Sequence[SubjectInfo] = (), arrival_time_us: int = -1
    ) -> LabeledResult:
        """Wrap ``frame``; ``subjects`` (the session's, from ``opened``/``description``) name the
        markers (a subject not among them gets its marker indices as names)."""
        names = {s.name: s.markers for s in subjects}
        out = []
        for s in frame.subjects:
            markers = names.get(s.name)
            if markers is None or len(markers) != s.positions.shape[0]:
                markers = tuple(str(i) for i in range(s.positions.shape[0]))
            out.append(
                SubjectResult(s.name, markers, s.positions, s.flags, s.point_index, s.confidence)
            )
        return LabeledResult(
            session=frame.session,
            seq=frame.seq,
            source_frame=frame.source_frame,
            source_time_us=frame.source_time_us,
            receive_time_us=frame.receive_time_us,
            publish_time_us=frame.publish_time_us,
            arrival_time_us=arrival_time_us,
            skipped=frame.skipped,
            subjects=tuple(out),
            unlabeled=frame.unlabeled,
            unlabeled_ids=frame.unlabeled_ids,
            unlabeled_index=frame.unlabeled_index,
            message=frame,
        )

    # --- all markers at once -------------------------------------------------------------
    @cached_property
    def labels(self) -> tuple[str, ...]:
        """``Subject:Marker`` of every marker, subjects in session order."""
        return tuple(label for s in self.subjects for label in s.labels)

    @cached_property
    def positions(self) -> F32:
        """(M_total, 3) positions of every marker, in :attr:`labels` order."""
        if not self.subjects:
            return np.zeros((0, 3), dtype=np.float32)
        return np.concatenate([s.positions for s in self.subjects])

    @cached_property
    def flags(self) -> U8:
        """(M_total,) flags of every marker."""
        if not self.subjects:
            return np.zeros(0, dtype=np.uint8)
        return np.concatenate([s.flags for s in self.subjects])

    @cached_property
    def point_index(self) -> I32:
        """(M_total,) input point index of every marker (-1 = none)."""
        if not self.subjects:
            return np.zeros(0, dtype=np.int32)
        return np.concatenate([s.point_index for s in self.subjects])

    def subject(self, name: str) -> SubjectResult:
        """The subject called ``name`` (KeyError if the session has none)."""
        for s in self.subjects:
            if s.name == name:
                return s
        raise KeyError(f"no subject {name!r} in session {self.session!r}")

    # --- times ---------------------------------------------------------------------------
    @property
    def server_latency_ms(self) -> float:
        """Receive → publish time inside the server, milliseconds."""
        return (self.publish_time_us - self.receive_time_us) / 1000.0

    @property
    def latency_ms(self) -> float:
        """Server receive → arrival at this client, milliseconds (both wall clocks: exact on one
        machine, off by the clock offset across machines); NaN when the arrival is unknown."""
        if self.arrival_time_us < 0:
            return float("nan")
        return (self.arrival_time_us - self.receive_time_us) / 1000.0

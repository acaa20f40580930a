"""The sequence numbers of one session's frames: gaps, late and duplicate frames.

A sender increments ``seq`` (uint32, wrapping to 0) for every frame (docs/protocol.md §3). The
server compares each frame's ``seq`` with the newest one it has seen, in serial-number
arithmetic (RFC 1982: the difference modulo 2³², ahead when under 2³¹), and remembers which of
the last :data:`SEQ_WINDOW` numbers arrived:

- **ahead** of the newest by d: it is new; the d - 1 numbers in between have not arrived and
  count in :attr:`SequenceTracker.missing`, until one of them arrives late;
- **equal** to one seen in the window: a **duplicate**;
- **behind** the newest, within the window, not seen before: **late** (it was counted missing
  and no longer is);
- **behind** by more than the window (or from before a restart): late too, unless the next
  frame follows it (``seq`` one more): the sender started a new sequence (it restarted), which
  counts in :attr:`SequenceTracker.restarts` and is followed from there on (the frame that
  began it stays late: one frame). A jump **ahead** by more than :data:`MAX_SEQ_JUMP` is a
  restart too, so that a sender starting again from another number is not counted as millions
  of frames lost.

No I/O and no clock: :meth:`SequenceTracker.observe` takes a ``seq`` and says what it is; the
session decides what to do with it (realtime sessions drop late and duplicate frames, lossless
ones label every frame in the order received).
"""

from __future__ import annotations

from typing import Literal

from mocaplabel.errors import InputError

#: Sequence numbers remembered behind the newest one (frames): a frame this much older than
#: the newest can still be told late or duplicate. 1,024 frames = 8.5 s at 120 Hz.
SEQ_WINDOW = 1024
#: Largest jump ahead counted as frames that never arrived (frames); a larger one is a new
#: sequence (the sender restarted). 65,536 frames = 9 minutes at 120 Hz.
MAX_SEQ_JUMP = 65536
_MOD = 2**32
_HALF = 2**31

Verdict = Literal["new", "late", "duplicate"]


class SequenceTracker:
    """Follows one session's ``seq`` numbers (the rules are in the module docstring).

    Counters: :attr:`missing` numbers that never arrived (so far: a gap at the very end of a
    stream is not seen), :attr:`late` and :attr:`duplicate` frames, :attr:`restarts` of the
    sender's sequence. :attr:`newest` is the newest ``seq`` seen (None before the first).
    """

    def __init__(self, window: int = SEQ_WINDOW, max_jump: int = MAX_SEQ_JUMP) -> None:
        if not 1 <= window <= max_jump < _HALF:
            raise InputError(
                f"need 1 <= window <= max_jump < 2**31, got window {window}, max_jump {max_jump}"
            )
        self.window = int(window)
        self.max_jump = int(max_jump)
        self.newest: int | None = None
        self.missing = 0
        self.late = 0
        self.duplicate = 0
        self.restarts = 0
        self._seen = 0  # bit k: newest - k has arrived (k < window)
        self._span = 0  # numbers followed behind the newest, itself included (at most window)
        self._restart_at: int | None = None  # a seq that would confirm a restart

    def observe(self, seq: int) -> Verdict:
        """Take the ``seq`` (0..2³²-1) of a frame that arrived; say whether it is new, late
        or a duplicate, and count it."""
        if not 0 <= seq < _MOD:
            raise InputError(f"seq must be in 0..{_MOD - 1}, got {seq}")
        if self.newest is None:
            self._start(seq)
            return "new"
        ahead = (seq - self.newest) % _MOD
        if ahead == 0:
            self.duplicate += 1
            return "duplicate"
        if ahead < _HALF:
            if ahead > self.max_jump:
                self.restarts += 1
                self._start(seq)
                return "new"
            self.missing += ahead - 1
            self._seen = ((self._seen << ahead) | 1) & ((1 << self.window) - 1)
            self._span = min(self._span + ahead, self.window)
            self.newest = seq
            self._restart_at = None
            return "new"
        behind = _MOD - ahead
        if behind < self._span:
            bit = 1 << behind
            if self._seen & bit:
                self.duplicate += 1
                return "duplicate"
            self._seen |= bit
            self.missing -= 1
            self.late += 1
            return "late"
        if self._restart_at == seq:
            self.restarts += 1
            self._start(seq)
            return "new"
        self._restart_at = (seq + 1) % _MOD
        self.late += 1
        return "late"

    def _start(self, seq: int) -> None:
        self.newest = seq
        self._seen = 1
        self._span = 1
        self._restart_at = None

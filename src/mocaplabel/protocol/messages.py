"""The messages of the mocaplabel wire protocol, as frozen dataclasses validated on construction.

Only :mod:`mocaplabel.protocol.codec` knows the wire format; these classes know what a valid
message is. Every constructor raises :class:`mocaplabel.errors.ProtocolError` (``BAD_FIELD``,
``TOO_LARGE`` or ``BAD_POINTS``) for invalid values and converts arrays to read-only C-contiguous
numpy arrays of exactly the documented dtype. Positions are in the session's units (millimetres
unless the session was opened with other ``units``); times are integer microseconds.

Classes that hold arrays compare by identity (``eq=False``); use :func:`messages_equal` to compare
two messages by value (NaN equal to NaN).

Every request but ``Frame`` (whose ``seq`` plays that part) has an optional ``id``, an integer
0..UINT32_MAX the client chooses; the server repeats it in the reply (``Opened``,
``Subscribed``, ``Description``, ``Closed``, ``Stats``, ``Sessions``) or the ``Error`` that
answers the request. None (the default) is left out of the wire form, so a client that never
sets it sees exactly the messages it always saw.

``Frame``, ``Reset`` and ``Close`` have an optional ``token`` (revision 3): the session's own
token, which ``Opened`` carries when the server requires a token; a request with it may act on
the session from any connection (docs/protocol.md §1.3). It is left out of the wire form when
None, like ``id``.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, fields
from types import MappingProxyType
from typing import Any, Literal, TypeAlias, Union

import numpy as np
from numpy.typing import NDArray

from mocaplabel.errors import ProtocolError
from mocaplabel.protocol.limits import (
    FORBIDDEN_NAME_CHARACTERS,
    MAX_MARKERS,
    MAX_MODEL_BYTES,
    MAX_NAME_LENGTH,
    MAX_POINTS_PER_FRAME,
    MAX_SESSIONS_LISTED,
    MAX_SOURCE_BYTES,
    MAX_STATS_VALUES,
    MAX_SUBJECTS,
    MAX_TEXT_BYTES,
    MAX_TOKEN_BYTES,
    ErrorCode,
)

Mode: TypeAlias = Literal["realtime", "lossless"]
Units: TypeAlias = Literal["mm", "cm", "m"]
SubscribeFormat: TypeAlias = Literal["msgpack", "json"]

MODES: tuple[str, ...] = ("realtime", "lossless")
UNITS: tuple[str, ...] = ("mm", "cm", "m")
UP_AXES: tuple[str, ...] = ("z", "y")
"""A capture's up axis: ``z`` (right-handed Z up) or ``y`` (right-handed Y up)."""
FORMATS: tuple[str, ...] = ("msgpack", "json")

_SOURCE_URL = re.compile(r"[a-z][a-z0-9+.-]*://[!-~]+")
UINT32_MAX = 2**32 - 1
INT64_MIN = -(2**63)
INT64_MAX = 2**63 - 1
MAX_RATE_HZ = 100_000.0
MAX_TRAIN_FRAMES = 1_000_000

FLAG_OCCLUDED = 0x01
FLAG_MEASURED = 0x02
FLAG_RECOVERED = 0x04
FLAG_HAS_MODEL = 0x08
FLAG_UNLABELED = 0x10

_STAT_KEY = re.compile(r"[a-z][^\s/#*,?\[\]{}]*\Z")


def _bad(message: str, code: ErrorCode = ErrorCode.BAD_FIELD) -> ProtocolError:
    return ProtocolError(code, message)


def _set(obj: object, name: str, value: object) -> None:
    object.__setattr__(obj, name, value)


# ---------------------------------------------------------------------------------- scalars


def check_name(value: object, what: str, *, allow_colon: bool = True) -> str:
    """Return ``value`` if it is a valid session, subject or marker name, else raise BAD_FIELD.

    Valid names are 1..MAX_NAME_LENGTH UTF-8 bytes of printable characters, with no whitespace and
    none of ``/ # * , ? [ ] { }`` (names become OSC address parts). Subject and marker names also
    may not contain ``:`` (the label separator), which ``allow_colon=False`` enforces.
    """
    if not isinstance(value, str):
        raise _bad(f"{what} must be a string, got {type(value).__name__}")
    if not value:
        raise _bad(f"{what} must not be empty")
    if len(value.encode("utf-8", "surrogatepass")) > MAX_NAME_LENGTH:
        raise _bad(f"{what} {value[:80]!r} is longer than {MAX_NAME_LENGTH} UTF-8 bytes")
    for ch in value:
        if ch in FORBIDDEN_NAME_CHARACTERS or ch.isspace() or not ch.isprintable():
            raise _bad(f"{what} {value!r} contains the forbidden character {ch!r}")
        if ch == ":" and not allow_colon:
            raise _bad(f"{what} {value!r} contains ':' (the Subject:Marker separator)")
        if 0xD800 <= ord(ch) <= 0xDFFF:
            raise _bad(f"{what} {value!r} is not valid Unicode")
    return value


def _text(value: object, what: str, *, limit: int = MAX_TEXT_BYTES, truncate: bool = False) -> str:
    """``value`` if it is a string of at most ``limit`` UTF-8 bytes. With ``truncate`` (free
    text the server writes), longer text is cut and lone surrogates are replaced instead."""
    if not isinstance(value, str):
        raise _bad(f"{what} must be a string, got {type(value).__name__}")
    try:
        encoded = value.encode("utf-8")
    except UnicodeEncodeError as exc:
        if not truncate:
            raise _bad(f"{what} is not valid Unicode") from exc
        encoded = value.encode("utf-8", "replace")  # lone surrogates become "?"
        value = encoded.decode("utf-8")
    if len(encoded) > limit:
        if truncate:
            return encoded[:limit].decode("utf-8", "ignore")
        raise _bad(
            f"{what} is {len(encoded)} UTF-8 bytes, over the limit of {limit}", ErrorCode.TOO_LARGE
        )
    return value


def _int(value: object, what: str, low: int, high: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise _bad(f"{what} must be an integer, got {type(value).__name__}")
    result = int(value)
    if not low <= result <= high:
        raise _bad(f"{what} = {result} is outside [{low}, {high}]")
    return result


def _request_id(value: object) -> int | None:
    """An optional request ``id``: None, or an integer 0..UINT32_MAX."""
    return None if value is None else _int(value, "id", 0, UINT32_MAX)


def _token(value: object) -> str | None:
    """An optional session ``token``: None, or 1..MAX_TOKEN_BYTES printable ASCII characters
    without spaces (it also travels in HTTP headers). The value is never quoted in an error."""
    if value is None:
        return None
    if not isinstance(value, str):
        raise _bad(f"token must be a string, got {type(value).__name__}")
    if not value or len(value) > MAX_TOKEN_BYTES:
        raise _bad(f"token must be 1..{MAX_TOKEN_BYTES} characters, got {len(value)}")
    if not (value.isascii() and value.isprintable()) or " " in value:
        raise _bad("token must be printable ASCII without spaces")
    return value


def _flag(value: object, what: str) -> bool | None:
    """An optional boolean: None, True or False (not an integer)."""
    if value is None or isinstance(value, bool):
        return value
    if isinstance(value, np.bool_):
        return bool(value)
    raise _bad(f"{what} must be a boolean, got {type(value).__name__}")


def _float(value: object, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise _bad(f"{what} must be a number, got {type(value).__name__}")
    try:
        return float(value)
    except OverflowError:  # an integer beyond the float range
        return math.inf if value > 0 else -math.inf


def _choice(value: object, what: str, choices: tuple[str, ...]) -> str:
    if not isinstance(value, str) or value not in choices:
        raise _bad(f"{what} must be one of {', '.join(map(repr, choices))}, got {value!r}")
    return value


def _tuple(value: object, what: str, limit: int) -> tuple[Any, ...]:
    if isinstance(value, str | bytes | Mapping) or not isinstance(value, Iterable):
        raise _bad(f"{what} must be a sequence, got {type(value).__name__}")
    if isinstance(value, tuple | list) and len(value) > limit:
        raise _bad(f"{what} has {len(value)} items, over the limit of {limit}", ErrorCode.TOO_LARGE)
    result = tuple(value)
    if len(result) > limit:
        raise _bad(
            f"{what} has {len(result)} items, over the limit of {limit}", ErrorCode.TOO_LARGE
        )
    return result


# ---------------------------------------------------------------------------------- arrays


def _array(
    value: object,
    what: str,
    dtype: type[np.generic],
    columns: int | None,
    *,
    rows: int | None = None,
    max_rows: int,
    finite: bool = False,
    low: float | None = None,
    high: float | None = None,
) -> NDArray[Any]:
    """Convert ``value`` to a read-only C-contiguous array of ``dtype`` and shape (N,) / (N, c)."""
    try:
        arr = np.asarray(value)
    except Exception as exc:  # numpy raises many kinds for ragged or odd input
        raise _bad(f"{what} cannot be converted to an array: {exc}") from exc
    kinds = "fiu" if np.dtype(dtype).kind == "f" else "iu"
    if arr.size == 0 and arr.ndim >= 1:
        arr = arr.reshape((0,) if columns is None else (0, columns)).astype(dtype)
    if arr.dtype.kind not in kinds:
        raise _bad(f"{what} must hold numbers of kind {dtype.__name__}, got dtype {arr.dtype}")
    expected_ndim = 1 if columns is None else 2
    if arr.ndim != expected_ndim or (columns is not None and arr.shape[1] != columns):
        shape = "(N,)" if columns is None else f"(N, {columns})"
        raise _bad(f"{what} must have shape {shape}, got {arr.shape}")
    n = arr.shape[0]
    if n > max_rows:
        raise _bad(f"{what} has {n} rows, over the limit of {max_rows}", ErrorCode.TOO_LARGE)
    if rows is not None and n != rows:
        raise _bad(f"{what} has {n} rows, expected {rows}")
    if arr.dtype.kind in "iu" and np.dtype(dtype).kind in "iu" and arr.size:
        info = np.iinfo(np.dtype(dtype))
        lo = info.min if low is None else max(info.min, int(low))
        hi = info.max if high is None else min(info.max, int(high))
        if int(arr.min()) < lo or int(arr.max()) > hi:
            raise _bad(f"{what} has values outside [{lo}, {hi}]")
    with np.errstate(over="ignore", invalid="ignore"):
        out = arr.astype(dtype, order="C", copy=arr.flags.writeable or arr.dtype != dtype)
    if not out.flags.c_contiguous:
        out = np.ascontiguousarray(out)
    if out.dtype.kind == "f" and out.size:
        if finite:
            if not bool(np.all(np.isfinite(out))):
                raise _bad(f"{what} contains NaN or infinite values", ErrorCode.BAD_POINTS)
        elif bool(np.any(np.isinf(out))):
            raise _bad(f"{what} contains infinite values", ErrorCode.BAD_POINTS)
        if low is not None or high is not None:
            valid = out[~np.isnan(out)]
            lo_f = -math.inf if low is None else low
            hi_f = math.inf if high is None else high
            if valid.size and (float(valid.min()) < lo_f or float(valid.max()) > hi_f):
                raise _bad(f"{what} has values outside [{lo_f}, {hi_f}]")
    if out.flags.writeable:
        out.setflags(write=False)
    return out


def _points(
    value: object, what: str, *, max_rows: int, finite: bool, rows: int | None = None
) -> NDArray[np.float32]:
    return _array(value, what, np.float32, 3, rows=rows, max_rows=max_rows, finite=finite)


# ---------------------------------------------------------------------------------- labels


def split_label(label: str) -> tuple[str, str]:
    """Split a ``Subject:Marker`` label into its two names (raise BAD_FIELD if malformed)."""
    if not isinstance(label, str) or label.count(":") != 1:
        raise _bad(f"label {label!r} must be 'Subject:Marker' with exactly one ':'")
    subject, marker = label.split(":")
    check_name(subject, f"subject of label {label!r}", allow_colon=False)
    check_name(marker, f"marker of label {label!r}", allow_colon=False)
    return subject, marker


# ---------------------------------------------------------------------------------- client → server


@dataclass(frozen=True, eq=False)
class Open:
    """Open a labeling session (client → server).

    Give either ``labels`` with ``first_points`` (a labeled first frame: ``first_points[i]`` is the
    position of ``labels[i]``, shape (len(labels), 3), float32, session units, NaN = marker absent)
    or ``models`` (model-file JSON texts, each at most MAX_MODEL_BYTES), never both.
    ``rate`` is the capture rate in Hz; ``count`` how many copies of each model to look for;
    ``labeler`` the labeling algorithm's name; ``train_frames`` the training-window length;
    ``id`` the optional request id repeated in the reply; ``events`` (revision 2): this
    connection also gets the session's events (``Restarted``) and, should the session fail, the
    ``Error`` saying so, without subscribing (None, the default, is left out of the wire form);
    ``up`` (revision 5): the capture's up axis, ``"z"`` or ``"y"`` (None, left out of the wire
    form: not said, taken as Z up), which the OSC presets turn to the engine's axes;
    ``source`` (revision 7): a capture system's URL (``qtm://HOST[:PORT]``) the server pulls
    the session's frames from itself; at most MAX_SOURCE_BYTES, ``scheme://rest`` without
    spaces (the server says whether it knows the scheme); None (the default) is left out.
    """

    session: str
    rate: float
    mode: Mode = "realtime"
    units: Units = "mm"
    labels: tuple[str, ...] = ()
    first_points: NDArray[np.float32] | None = None
    models: tuple[str, ...] = ()
    count: int = 1
    labeler: str = "online"
    train_frames: int = 50
    id: int | None = None
    events: bool | None = None
    up: str | None = None
    source: str | None = None

    def __post_init__(self) -> None:
        _set(self, "id", _request_id(self.id))
        _set(self, "events", _flag(self.events, "events"))
        if self.up is not None:
            _choice(self.up, "up", UP_AXES)
        check_name(self.session, "session")
        if self.source is not None:
            source = _text(self.source, "source", limit=MAX_SOURCE_BYTES)
            if not _SOURCE_URL.fullmatch(source):
                raise _bad(f"source must be a URL such as qtm://HOST[:PORT], got {source!r}")
        rate = _float(self.rate, "rate")
        if not (math.isfinite(rate) and 0.0 < rate <= MAX_RATE_HZ):
            raise _bad(f"rate = {rate} Hz must be in (0, {MAX_RATE_HZ:g}]")
        _set(self, "rate", rate)
        _choice(self.mode, "mode", MODES)
        _choice(self.units, "units", UNITS)
        labels = _tuple(self.labels, "labels", MAX_MARKERS)
        subjects: set[str] = set()
        for label in labels:
            subjects.add(split_label(label)[0])
        if len(set(labels)) != len(labels):
            raise _bad("labels contain duplicates")
        if len(subjects) > MAX_SUBJECTS:
            raise _bad(
                f"labels name {len(subjects)} subjects, over the limit of {MAX_SUBJECTS}",
                ErrorCode.TOO_LARGE,
            )
        _set(self, "labels", labels)
        models = _tuple(self.models, "models", MAX_SUBJECTS)
        for i, model in enumerate(models):
            _text(model, f"models[{i}]", limit=MAX_MODEL_BYTES)
        _set(self, "models", models)
        if self.first_points is not None:
            _set(
                self,
                "first_points",
                _points(
                    self.first_points,
                    "first_points",
                    max_rows=MAX_MARKERS,
                    finite=False,
                    rows=len(labels),
                ),
            )
        has_first = bool(labels) or self.first_points is not None
        if has_first and models:
            raise _bad("give either labels with first_points or models, not both")
        if not has_first and not models:
            raise _bad("give either labels with first_points or models")
        if has_first and (not labels or self.first_points is None):
            raise _bad("labels and first_points must be given together")
        _set(self, "count", _int(self.count, "count", 1, MAX_SUBJECTS))
        check_name(self.labeler, "labeler")
        _set(self, "train_frames", _int(self.train_frames, "train_frames", 1, MAX_TRAIN_FRAMES))

    def subject_names(self) -> tuple[str, ...]:
        """Subject names of ``labels`` in first-appearance order (empty when opened from models)."""
        return tuple(dict.fromkeys(split_label(label)[0] for label in self.labels))


@dataclass(frozen=True, eq=False)
class Frame:
    """One frame of unlabeled points (client → server, UDP or WebSocket).

    ``points``: (N, 3) float32, finite, session units, N <= MAX_POINTS_PER_FRAME.
    ``seq``: uint32 the sender increments per frame (wraps at 2**32).
    ``source_frame`` / ``source_time_us``: the capture system's frame number and time in
    microseconds, -1 = unknown. ``track_ids``: optional (N,) int32 ids from the source tracker.
    ``token``: the session's token (revision 3), which a server requiring a token needs on
    every UDP frame, and on a WebSocket frame from a connection that did not open the session.
    """

    session: str
    seq: int
    points: NDArray[np.float32]
    source_frame: int = -1
    source_time_us: int = -1
    track_ids: NDArray[np.int32] | None = None
    token: str | None = field(default=None, repr=False)  # a secret: never in a repr

    def __post_init__(self) -> None:
        seq = _int(self.seq, "seq", 0, UINT32_MAX)
        _set(self, "seq", seq)
        try:
            check_name(self.session, "session")
            points = _points(self.points, "points", max_rows=MAX_POINTS_PER_FRAME, finite=True)
            _set(self, "points", points)
            _set(self, "source_frame", _int(self.source_frame, "source_frame", -1, INT64_MAX))
            _set(self, "source_time_us", _int(self.source_time_us, "source_time_us", -1, INT64_MAX))
            if self.track_ids is not None:
                ids = _array(
                    self.track_ids,
                    "track_ids",
                    np.int32,
                    None,
                    rows=points.shape[0],
                    max_rows=MAX_POINTS_PER_FRAME,
                )
                _set(self, "track_ids", ids)
            _set(self, "token", _token(self.token))
        except ProtocolError as exc:
            raise ProtocolError(exc.code, exc.message, seq) from None


@dataclass(frozen=True)
class Subscribe:
    """Subscribe this connection to a session's labeled frames, as msgpack or JSON messages;
    with ``events`` (revision 2) also to its events (``Restarted``), in order with the frames.
    With ``wait`` (revision 4) a session not open yet is waited for: ``Subscribed`` comes at
    once and the frames of the session opened under that name follow from its first."""

    session: str
    format: SubscribeFormat = "msgpack"
    id: int | None = None
    events: bool | None = None
    wait: bool | None = None

    def __post_init__(self) -> None:
        _set(self, "id", _request_id(self.id))
        _set(self, "events", _flag(self.events, "events"))
        _set(self, "wait", _flag(self.wait, "wait"))
        check_name(self.session, "session")
        _choice(self.format, "format", FORMATS)


@dataclass(frozen=True)
class Unsubscribe:
    """Stop receiving a session's labeled frames on this connection."""

    session: str
    id: int | None = None

    def __post_init__(self) -> None:
        _set(self, "id", _request_id(self.id))
        check_name(self.session, "session")


@dataclass(frozen=True)
class Describe:
    """Ask for a session's rate, mode, subjects and marker names (answered by ``Description``)."""

    session: str
    id: int | None = None

    def __post_init__(self) -> None:
        _set(self, "id", _request_id(self.id))
        check_name(self.session, "session")


@dataclass(frozen=True)
class Reset:
    """Forget a session's tracking state (re-identify subjects from the next frame).
    ``token``: the session's token (revision 3; see ``Frame``)."""

    session: str
    id: int | None = None
    token: str | None = field(default=None, repr=False)  # a secret: never in a repr

    def __post_init__(self) -> None:
        _set(self, "id", _request_id(self.id))
        check_name(self.session, "session")
        _set(self, "token", _token(self.token))


@dataclass(frozen=True)
class Close:
    """Close a session (answered by ``Closed``, also sent to its subscribers).
    ``token``: the session's token (revision 3; see ``Frame``)."""

    session: str
    id: int | None = None
    token: str | None = field(default=None, repr=False)  # a secret: never in a repr

    def __post_init__(self) -> None:
        _set(self, "id", _request_id(self.id))
        check_name(self.session, "session")
        _set(self, "token", _token(self.token))


@dataclass(frozen=True)
class GetStats:
    """Ask for counters of one session, or of the whole server when ``session`` is None."""

    session: str | None = None
    id: int | None = None

    def __post_init__(self) -> None:
        _set(self, "id", _request_id(self.id))
        if self.session is not None:
            check_name(self.session, "session")


@dataclass(frozen=True)
class ListSessions:
    """Ask for the sessions the server holds (revision 6; answered by ``Sessions``)."""

    id: int | None = None

    def __post_init__(self) -> None:
        _set(self, "id", _request_id(self.id))


# ---------------------------------------------------------------------------------- server → client


@dataclass(frozen=True)
class SubjectInfo:
    """A subject's name and its marker names, in the order of its ``SubjectFrame`` arrays."""

    name: str
    markers: tuple[str, ...]

    def __post_init__(self) -> None:
        check_name(self.name, "subject name", allow_colon=False)
        markers = _tuple(self.markers, f"markers of subject {self.name!r}", MAX_MARKERS)
        for marker in markers:
            check_name(marker, f"marker of subject {self.name!r}", allow_colon=False)
        if len(set(markers)) != len(markers):
            raise _bad(f"markers of subject {self.name!r} contain duplicates")
        _set(self, "markers", markers)


def _subject_infos(value: object, what: str) -> tuple[SubjectInfo, ...]:
    subjects = _tuple(value, what, MAX_SUBJECTS)
    for s in subjects:
        if not isinstance(s, SubjectInfo):
            raise _bad(f"{what} must hold SubjectInfo, got {type(s).__name__}")
    if len({s.name for s in subjects}) != len(subjects):
        raise _bad(f"{what} contain duplicate subject names")
    total = sum(len(s.markers) for s in subjects)
    if total > MAX_MARKERS:
        raise _bad(
            f"{what} have {total} markers, over the limit of {MAX_MARKERS}", ErrorCode.TOO_LARGE
        )
    return subjects


@dataclass(frozen=True)
class Opened:
    """Reply to ``Open``: the session's subjects and their markers (``id``: the request's).
    ``token`` (revision 3): the session's own token, sent only by a server that requires a
    token; whoever holds it may send the session's frames, reset or close it."""

    session: str
    subjects: tuple[SubjectInfo, ...]
    id: int | None = None
    token: str | None = field(default=None, repr=False)  # a secret: never in a repr

    def __post_init__(self) -> None:
        _set(self, "id", _request_id(self.id))
        check_name(self.session, "session")
        _set(self, "subjects", _subject_infos(self.subjects, "subjects"))
        _set(self, "token", _token(self.token))


@dataclass(frozen=True)
class Subscribed:
    """Reply to ``Subscribe``: labeled frames of ``session`` follow on this connection."""

    session: str
    id: int | None = None

    def __post_init__(self) -> None:
        _set(self, "id", _request_id(self.id))
        check_name(self.session, "session")


@dataclass(frozen=True)
class Description:
    """Reply to ``Describe``: rate in Hz, mode and subjects of a session."""

    session: str
    rate: float
    mode: str
    subjects: tuple[SubjectInfo, ...]
    id: int | None = None

    def __post_init__(self) -> None:
        _set(self, "id", _request_id(self.id))
        check_name(self.session, "session")
        rate = _float(self.rate, "rate")
        if not (math.isfinite(rate) and 0.0 < rate <= MAX_RATE_HZ):
            raise _bad(f"rate = {rate} Hz must be in (0, {MAX_RATE_HZ:g}]")
        _set(self, "rate", rate)
        _choice(self.mode, "mode", MODES)
        _set(self, "subjects", _subject_infos(self.subjects, "subjects"))


SESSION_STATES: tuple[str, ...] = ("opening", "open", "closing", "closed")
"""A session's state: its worker starting, labeling, finishing its frames, ended."""


@dataclass(frozen=True)
class Sessions:
    """Reply to ``ListSessions`` (revision 6): every session's name and its state
    (:data:`SESSION_STATES`, ``states[i]`` of ``names[i]``), in the order they were opened."""

    names: tuple[str, ...]
    states: tuple[str, ...]
    id: int | None = None

    def __post_init__(self) -> None:
        _set(self, "id", _request_id(self.id))
        names = _tuple(self.names, "names", MAX_SESSIONS_LISTED)
        states = _tuple(self.states, "states", MAX_SESSIONS_LISTED)
        if len(names) != len(states):
            raise _bad(f"{len(names)} names but {len(states)} states")
        for name in names:
            check_name(name, "session")
        for state in states:
            _choice(state, "state", SESSION_STATES)
        _set(self, "names", names)
        _set(self, "states", states)


@dataclass(frozen=True)
class Closed:
    """A session was closed; ``reason`` is free text (truncated to MAX_TEXT_BYTES). ``id`` is
    set in the reply to a ``Close``, never in the notice a subscriber gets."""

    session: str
    reason: str = ""
    id: int | None = None

    def __post_init__(self) -> None:
        _set(self, "id", _request_id(self.id))
        check_name(self.session, "session")
        _set(self, "reason", _text(self.reason, "reason", truncate=True))


@dataclass(frozen=True)
class Restarted:
    """A session's labeling worker stopped and a new one took over (server → client, revision
    2; sent to the subscribers and the opener that asked for ``events``).

    ``reason``: why the worker stopped (free text, truncated to MAX_TEXT_BYTES). The frames
    affected are those the session had accepted and not yet published when it stopped (the
    one in the worker, and those waiting): ``first_seq`` and ``last_seq`` are the ``seq`` of
    the first and the last of them in the order received (None, both, when there were none);
    ``relabeled`` of them are labeled by the new worker (their labeled frames follow this
    message), ``lost`` are not (realtime: a newer frame came; or a frame that was in the worker
    at three of its deaths, given up). ``replayed``: frames since the last snapshot of the
    labeler's state that the new worker labeled again to rebuild it (not published again);
    ``restarts``: how many times this session's worker has been restarted, this one included.
    """

    session: str
    reason: str = ""
    first_seq: int | None = None
    last_seq: int | None = None
    relabeled: int = 0
    lost: int = 0
    replayed: int = 0
    restarts: int = 1

    def __post_init__(self) -> None:
        check_name(self.session, "session")
        _set(self, "reason", _text(self.reason, "reason", truncate=True))
        for name in ("first_seq", "last_seq"):
            value = getattr(self, name)
            if value is not None:
                _set(self, name, _int(value, name, 0, UINT32_MAX))
        for name in ("relabeled", "lost", "replayed", "restarts"):
            _set(self, name, _int(getattr(self, name), name, 0, UINT32_MAX))
        if (self.first_seq is None) != (self.last_seq is None):
            raise _bad("first_seq and last_seq are given together, or neither")
        if (self.first_seq is None) != (self.relabeled + self.lost == 0):
            raise _bad(
                "first_seq and last_seq are given exactly when frames were affected "
                "(relabeled + lost > 0)"
            )
        if self.restarts < 1:
            raise _bad(f"restarts = {self.restarts} must be at least 1")


@dataclass(frozen=True, eq=False)
class SubjectFrame:
    """One subject's markers in a labeled frame; M = number of the subject's markers.

    ``positions``: (M, 3) float32, session units, NaN where the marker is occluded.
    ``flags``: (M,) uint8 NatNet bits (0x01 occluded, 0x02 measured, 0x04 recovered,
    0x08 has model, 0x10 unlabeled). ``point_index``: (M,) int32 index of the input point that
    was labeled with this marker, -1 if none. ``confidence``: (M,) float32 in [0, 1].
    """

    name: str
    positions: NDArray[np.float32]
    flags: NDArray[np.uint8]
    point_index: NDArray[np.int32]
    confidence: NDArray[np.float32]

    def __post_init__(self) -> None:
        check_name(self.name, "subject name", allow_colon=False)
        what = f"subject {self.name!r}"
        positions = _points(self.positions, f"{what} positions", max_rows=MAX_MARKERS, finite=False)
        m = positions.shape[0]
        _set(self, "positions", positions)
        _set(
            self,
            "flags",
            _array(self.flags, f"{what} flags", np.uint8, None, rows=m, max_rows=MAX_MARKERS),
        )
        _set(
            self,
            "point_index",
            _array(
                self.point_index,
                f"{what} point_index",
                np.int32,
                None,
                rows=m,
                max_rows=MAX_MARKERS,
                low=-1,
            ),
        )
        conf = _array(
            self.confidence,
            f"{what} confidence",
            np.float32,
            None,
            rows=m,
            max_rows=MAX_MARKERS,
            low=0.0,
            high=1.0,
        )
        if conf.size and bool(np.any(np.isnan(conf))):
            raise _bad(f"{what} confidence contains NaN", ErrorCode.BAD_POINTS)
        _set(self, "confidence", conf)


@dataclass(frozen=True, eq=False)
class LabeledFrame:
    """A labeled frame (server → subscribers).

    ``seq``, ``source_frame`` and ``source_time_us`` echo the input ``Frame``;
    ``receive_time_us`` / ``publish_time_us`` are the server's wall clock in microseconds since
    the Unix epoch (-1 = unknown). ``unlabeled``: (U, 3) float32 finite points no marker took,
    ``unlabeled_ids``: (U,) int32 stable track ids, ``unlabeled_index``: (U,) int32 input indices.
    ``skipped``: frames dropped (realtime mode) since the previous published frame.
    """

    session: str
    seq: int
    source_frame: int
    source_time_us: int
    receive_time_us: int
    publish_time_us: int
    subjects: tuple[SubjectFrame, ...]
    unlabeled: NDArray[np.float32]
    unlabeled_ids: NDArray[np.int32]
    unlabeled_index: NDArray[np.int32]
    skipped: int = 0

    def __post_init__(self) -> None:
        seq = _int(self.seq, "seq", 0, UINT32_MAX)
        _set(self, "seq", seq)
        try:
            check_name(self.session, "session")
            for name in ("source_frame", "source_time_us", "receive_time_us", "publish_time_us"):
                _set(self, name, _int(getattr(self, name), name, -1, INT64_MAX))
            subjects = _tuple(self.subjects, "subjects", MAX_SUBJECTS)
            for s in subjects:
                if not isinstance(s, SubjectFrame):
                    raise _bad(f"subjects must hold SubjectFrame, got {type(s).__name__}")
            if len({s.name for s in subjects}) != len(subjects):
                raise _bad("subjects contain duplicate names")
            if sum(s.positions.shape[0] for s in subjects) > MAX_MARKERS:
                raise _bad(f"subjects have more than {MAX_MARKERS} markers", ErrorCode.TOO_LARGE)
            _set(self, "subjects", subjects)
            unlabeled = _points(
                self.unlabeled, "unlabeled", max_rows=MAX_POINTS_PER_FRAME, finite=True
            )
            u = unlabeled.shape[0]
            _set(self, "unlabeled", unlabeled)
            _set(
                self,
                "unlabeled_ids",
                _array(
                    self.unlabeled_ids,
                    "unlabeled_ids",
                    np.int32,
                    None,
                    rows=u,
                    max_rows=MAX_POINTS_PER_FRAME,
                ),
            )
            _set(
                self,
                "unlabeled_index",
                _array(
                    self.unlabeled_index,
                    "unlabeled_index",
                    np.int32,
                    None,
                    rows=u,
                    max_rows=MAX_POINTS_PER_FRAME,
                    low=0,
                ),
            )
            _set(self, "skipped", _int(self.skipped, "skipped", 0, INT64_MAX))
        except ProtocolError as exc:
            raise ProtocolError(exc.code, exc.message, seq) from None


def _stats_values(value: object) -> Mapping[str, int | float]:
    if not isinstance(value, Mapping):
        raise _bad(f"stats values must be a mapping, got {type(value).__name__}")
    if len(value) > MAX_STATS_VALUES:
        raise _bad(
            f"stats has {len(value)} values, over the limit of {MAX_STATS_VALUES}",
            ErrorCode.TOO_LARGE,
        )
    out: dict[str, int | float] = {}
    for key, v in value.items():
        if (
            not isinstance(key, str)
            or not key
            or len(key.encode("utf-8", "surrogatepass")) > 2 * MAX_NAME_LENGTH
        ):
            raise _bad(
                f"stats key {key!r} must be a non-empty string of at most "
                f"{2 * MAX_NAME_LENGTH} bytes"
            )
        if _STAT_KEY.match(key) is None or not key.isprintable():
            raise _bad(
                f"stats key {key!r} must start with a-z and hold no whitespace or OSC syntax"
            )
        if isinstance(v, bool) or not isinstance(v, int | float | np.integer | np.floating):
            raise _bad(f"stats value {key!r} must be a number, got {type(v).__name__}")
        if isinstance(v, int | np.integer):
            out[key] = _int(v, f"stats value {key!r}", INT64_MIN, INT64_MAX)
        else:
            f = float(v)
            if math.isinf(f):
                raise _bad(f"stats value {key!r} is infinite")
            out[key] = f
    return MappingProxyType(out)


@dataclass(frozen=True, eq=False)
class Stats:
    """Counters of one session (or the whole server when ``session`` is None).

    ``values`` maps snake_case names (documented in docs/protocol.md) to ints or floats; it is
    copied on construction into a read-only mapping. Floats may be NaN (no data yet).
    """

    session: str | None
    values: Mapping[str, int | float]
    id: int | None = None

    def __post_init__(self) -> None:
        _set(self, "id", _request_id(self.id))
        if self.session is not None:
            check_name(self.session, "session")
        _set(self, "values", _stats_values(self.values))


@dataclass(frozen=True)
class Error:
    """An error reply: ``code``, a readable ``message`` (truncated to MAX_TEXT_BYTES), the
    offending frame's ``seq`` when known, the ``session`` it concerns when known (free text,
    not validated as a name, so it can quote an invalid one; truncated to MAX_TEXT_BYTES) and
    the ``id`` of the request it answers when that request had one."""

    code: ErrorCode
    message: str
    seq: int | None = None
    session: str | None = None
    id: int | None = None

    def __post_init__(self) -> None:
        _set(self, "id", _request_id(self.id))
        if isinstance(self.code, bool) or not isinstance(self.code, int):
            raise _bad(f"error code must be an integer, got {type(self.code).__name__}")
        try:
            _set(self, "code", ErrorCode(self.code))
        except ValueError as exc:
            raise _bad(f"unknown error code {self.code}") from exc
        _set(self, "message", _text(self.message, "message", truncate=True))
        if self.seq is not None:
            _set(self, "seq", _int(self.seq, "seq", 0, UINT32_MAX))
        if self.session is not None:
            _set(self, "session", _text(self.session, "session", truncate=True))

    @classmethod
    def from_exception(cls, exc: ProtocolError, session: str | None = None) -> Error:
        """The error reply for a :class:`ProtocolError` raised while decoding or validating:
        its ``seq``, ``session`` (unless ``session`` is given) and request id are repeated."""
        seq = exc.seq if exc.seq is not None and 0 <= exc.seq <= UINT32_MAX else None
        rid = exc.request_id
        if rid is not None and not 0 <= rid <= UINT32_MAX:
            rid = None
        return cls(exc.code, exc.message, seq, exc.session if session is None else session, rid)


Message: TypeAlias = Union[  # noqa: UP007 - a runtime alias used with isinstance
    Open,
    Frame,
    Subscribe,
    Unsubscribe,
    Describe,
    Reset,
    Close,
    GetStats,
    ListSessions,
    Opened,
    Subscribed,
    Description,
    Closed,
    LabeledFrame,
    Stats,
    Error,
    Restarted,
    Sessions,
]

CLIENT_MESSAGES: tuple[type, ...] = (
    Open,
    Frame,
    Subscribe,
    Unsubscribe,
    Describe,
    Reset,
    Close,
    GetStats,
    ListSessions,
)
"""Message types a client may send to a server."""

SERVER_MESSAGES: tuple[type, ...] = (
    Opened,
    Subscribed,
    Description,
    Closed,
    LabeledFrame,
    Stats,
    Error,
    Restarted,
    Sessions,
)
"""Message types a server sends to clients."""

MESSAGE_TYPES: tuple[type, ...] = CLIENT_MESSAGES + SERVER_MESSAGES


def _values_equal(a: object, b: object) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        if not (isinstance(a, np.ndarray) and isinstance(b, np.ndarray)):
            return False
        return (
            a.dtype == b.dtype
            and a.shape == b.shape
            and bool(np.array_equal(a, b, equal_nan=a.dtype.kind == "f"))
        )
    if isinstance(a, tuple) and isinstance(b, tuple):
        return len(a) == len(b) and all(_values_equal(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, Mapping) and isinstance(b, Mapping):
        return a.keys() == b.keys() and all(_values_equal(a[k], b[k]) for k in a)
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    if type(a) in (*MESSAGE_TYPES, SubjectInfo, SubjectFrame):
        return messages_equal(a, b)
    return type(a) is type(b) and a == b


def messages_equal(a: object, b: object) -> bool:
    """True if two messages (or sub-messages) have the same type and equal fields (NaN == NaN)."""
    if type(a) is not type(b) or not hasattr(a, "__dataclass_fields__"):
        return False
    return all(_values_equal(getattr(a, f.name), getattr(b, f.name)) for f in fields(a))  # type: ignore[arg-type]

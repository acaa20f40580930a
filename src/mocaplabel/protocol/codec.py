"""The msgpack and JSON codec of the mocaplabel wire protocol (specified in docs/protocol.md).

Every message is one map ``{"v": 1, "type": "<type name>", <field>: <value>, ...}``. In msgpack,
arrays travel as ``bin`` of little-endian bytes (float32 points row-major x, y, z: N * 12 bytes);
in JSON, as nested lists of numbers with NaN written as ``null``. Fields whose value is None are
omitted by the encoder; the decoder accepts them absent or nil/null.

:func:`decode` and :func:`decode_json` check the size before parsing, pass msgpack its length
limits (so a declared 100 MB array in a small buffer allocates nothing), check the version, the
type and every field, and raise only :class:`mocaplabel.errors.ProtocolError`.
"""

from __future__ import annotations

import contextlib
import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np

from mocaplabel.errors import ProtocolError
from mocaplabel.protocol.limits import (
    MAX_DATAGRAM_BYTES,
    MAX_MARKERS,
    MAX_MESSAGE_BYTES,
    MAX_MODEL_BYTES,
    MAX_POINTS_PER_FRAME,
    MAX_STATS_VALUES,
    MAX_SUBJECTS,
    PROTOCOL_VERSION,
    ErrorCode,
)
from mocaplabel.protocol.messages import (
    UINT32_MAX,
    Close,
    Closed,
    Describe,
    Description,
    Error,
    Frame,
    GetStats,
    LabeledFrame,
    ListSessions,
    Message,
    Open,
    Opened,
    Reset,
    Restarted,
    Sessions,
    Stats,
    SubjectFrame,
    SubjectInfo,
    Subscribe,
    Subscribed,
    Unsubscribe,
)

_MAX_ROWS = max(MAX_POINTS_PER_FRAME, MAX_MARKERS)
_UNPACK_LIMITS: dict[str, int] = {
    "max_str_len": MAX_MODEL_BYTES,
    "max_bin_len": _MAX_ROWS * 12,
    "max_array_len": _MAX_ROWS,
    "max_map_len": MAX_STATS_VALUES,
    "max_ext_len": 0,
}

# ----------------------------------------------------------------------------- field kinds
# A kind says how one field travels. Binary and JSON forms differ only for arrays.

_STR = "str"  # msgpack str / JSON string
_BOOL = "bool"  # msgpack true/false / JSON true/false
_INT = "int"  # integer
_FLOAT = "float"  # msgpack float 64 (int accepted) / JSON number
_STRS = "strs"  # array of str
_POINTS = "points"  # (N, 3) float32: bin N*12 / [[x, y, z], ...]
_F32 = "f32"  # (N,) float32: bin N*4 / [x, ...]
_I32 = "i32"  # (N,) int32: bin N*4 / [i, ...]
_U8 = "u8"  # (N,) uint8: bin N / [i, ...]
_SUBJECT_INFOS = "subject_infos"  # array of {"name", "markers"}
_SUBJECT_FRAMES = "subject_frames"  # array of {"name", "positions", "flags", ...}
_VALUES = "values"  # map str -> int | float (JSON null = NaN)

_ITEM_BYTES = {_POINTS: 12, _F32: 4, _I32: 4, _U8: 1}
_LE_DTYPE = {_POINTS: "<f4", _F32: "<f4", _I32: "<i4", _U8: "u1"}


@dataclass(frozen=True)
class _Field:
    name: str
    kind: str
    required: bool = True
    nullable: bool = False


@dataclass(frozen=True)
class _Spec:
    type_name: str
    cls: type
    fields: tuple[_Field, ...]


def _f(name: str, kind: str, required: bool = True, nullable: bool = False) -> _Field:
    return _Field(name, kind, required, nullable)


# The optional request id: on every request but frame, and on every reply to one.
_ID = _f("id", _INT, False, True)
# Revision 2: ask for a session's events (open: as its opener; subscribe: with its frames).
_EVENTS = _f("events", _BOOL, False, True)
# Revision 4: subscribe to a session not open yet.
_WAIT = _f("wait", _BOOL, False, True)
# Revision 7: the capture system the server pulls an open session's frames from.
_SOURCE = _f("source", _STR, False, True)
# Revision 3: the session's token (opened: given; frame, reset, close: presented).
_TOKEN = _f("token", _STR, False, True)


_SPECS: tuple[_Spec, ...] = (
    _Spec(
        "open",
        Open,
        (
            _f("session", _STR),
            _f("rate", _FLOAT),
            _f("mode", _STR, False),
            _f("units", _STR, False),
            _f("labels", _STRS, False),
            _f("first_points", _POINTS, False, True),
            _f("models", _STRS, False),
            _f("count", _INT, False),
            _f("labeler", _STR, False),
            _f("train_frames", _INT, False),
            _ID,
            _EVENTS,
            _f("up", _STR, False, True),  # revision 5: the capture's up axis
            _SOURCE,  # revision 7: the capture system the server pulls from
        ),
    ),
    _Spec(
        "frame",
        Frame,
        (
            _f("session", _STR),
            _f("seq", _INT),
            _f("points", _POINTS),
            _f("source_frame", _INT, False),
            _f("source_time_us", _INT, False),
            _f("track_ids", _I32, False, True),
            _TOKEN,
        ),
    ),
    _Spec(
        "subscribe",
        Subscribe,
        (_f("session", _STR), _f("format", _STR, False), _ID, _EVENTS, _WAIT),
    ),
    _Spec("unsubscribe", Unsubscribe, (_f("session", _STR), _ID)),
    _Spec("describe", Describe, (_f("session", _STR), _ID)),
    _Spec("reset", Reset, (_f("session", _STR), _ID, _TOKEN)),
    _Spec("close", Close, (_f("session", _STR), _ID, _TOKEN)),
    _Spec("get_stats", GetStats, (_f("session", _STR, False, True), _ID)),
    # Revision 6: the sessions a server holds.
    _Spec("list_sessions", ListSessions, (_ID,)),
    _Spec("sessions", Sessions, (_f("names", _STRS), _f("states", _STRS), _ID)),
    _Spec("opened", Opened, (_f("session", _STR), _f("subjects", _SUBJECT_INFOS), _ID, _TOKEN)),
    _Spec("subscribed", Subscribed, (_f("session", _STR), _ID)),
    _Spec(
        "description",
        Description,
        (
            _f("session", _STR),
            _f("rate", _FLOAT),
            _f("mode", _STR),
            _f("subjects", _SUBJECT_INFOS),
            _ID,
        ),
    ),
    _Spec("closed", Closed, (_f("session", _STR), _f("reason", _STR, False), _ID)),
    _Spec(
        "labeled_frame",
        LabeledFrame,
        (
            _f("session", _STR),
            _f("seq", _INT),
            _f("source_frame", _INT),
            _f("source_time_us", _INT),
            _f("receive_time_us", _INT),
            _f("publish_time_us", _INT),
            _f("subjects", _SUBJECT_FRAMES),
            _f("unlabeled", _POINTS),
            _f("unlabeled_ids", _I32),
            _f("unlabeled_index", _I32),
            _f("skipped", _INT, False),
        ),
    ),
    _Spec(
        "restarted",
        Restarted,
        (
            _f("session", _STR),
            _f("reason", _STR, False),
            _f("first_seq", _INT, False, True),
            _f("last_seq", _INT, False, True),
            _f("relabeled", _INT, False),
            _f("lost", _INT, False),
            _f("replayed", _INT, False),
            _f("restarts", _INT, False),
        ),
    ),
    _Spec("stats", Stats, (_f("session", _STR, False, True), _f("values", _VALUES), _ID)),
    _Spec(
        "error",
        Error,
        (
            _f("code", _INT),
            _f("message", _STR),
            _f("seq", _INT, False, True),
            _f("session", _STR, False, True),
            _ID,
        ),
    ),
)

_SUBJECT_INFO_FIELDS = (_f("name", _STR), _f("markers", _STRS))
_SUBJECT_FRAME_FIELDS = (
    _f("name", _STR),
    _f("positions", _POINTS),
    _f("flags", _U8),
    _f("point_index", _I32),
    _f("confidence", _F32),
)

SPEC_BY_TYPE: dict[str, _Spec] = {s.type_name: s for s in _SPECS}
_SPEC_BY_CLASS: dict[type, _Spec] = {s.cls: s for s in _SPECS}

TYPE_NAMES: dict[type, str] = {s.cls: s.type_name for s in _SPECS}
"""Wire type name of every message class (e.g. ``LabeledFrame`` → ``"labeled_frame"``)."""


def _bad(message: str, code: ErrorCode = ErrorCode.BAD_FIELD) -> ProtocolError:
    return ProtocolError(code, message)


# ----------------------------------------------------------------------------- encoding


def _encode_array(value: np.ndarray[Any, Any], kind: str, binary: bool) -> Any:
    if binary:
        return np.ascontiguousarray(value, dtype=_LE_DTYPE[kind]).tobytes()
    if value.dtype.kind == "f" and value.size and bool(np.any(np.isnan(value))):
        obj = value.astype(object)
        obj[np.isnan(value)] = None
        return obj.tolist()
    return value.tolist()


def _encode_value(value: Any, kind: str, binary: bool) -> Any:
    if kind in _ITEM_BYTES:
        return _encode_array(value, kind, binary)
    if kind == _STRS:
        return list(value)
    if kind == _SUBJECT_INFOS:
        return [_encode_fields(s, _SUBJECT_INFO_FIELDS, binary) for s in value]
    if kind == _SUBJECT_FRAMES:
        return [_encode_fields(s, _SUBJECT_FRAME_FIELDS, binary) for s in value]
    if kind == _VALUES:
        if binary:
            return dict(value)
        return {
            k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in value.items()
        }
    if kind == _FLOAT:
        return float(value)
    if kind == _INT:
        return int(value)
    if kind == _BOOL:
        return bool(value)
    return value


def _encode_fields(obj: object, fields: tuple[_Field, ...], binary: bool) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for field in fields:
        value = getattr(obj, field.name)
        if value is None:
            continue
        out[field.name] = _encode_value(value, field.kind, binary)
    return out


def _to_wire(msg: Message, binary: bool) -> dict[str, Any]:
    spec = _SPEC_BY_CLASS.get(type(msg))
    if spec is None:
        raise _bad(
            f"cannot encode {type(msg).__name__}: not a protocol message", ErrorCode.BAD_MESSAGE
        )
    out: dict[str, Any] = {"v": PROTOCOL_VERSION, "type": spec.type_name}
    out.update(_encode_fields(msg, spec.fields, binary))
    return out


def encode(msg: Message) -> bytes:
    """Encode a message as one msgpack map (the binary wire form).

    Raises ProtocolError BAD_MESSAGE for a non-message and TOO_LARGE if the result would exceed
    MAX_MESSAGE_BYTES.
    """
    data: bytes = msgpack.packb(_to_wire(msg, True), use_bin_type=True)
    if len(data) > MAX_MESSAGE_BYTES:
        raise _bad(
            f"encoded {TYPE_NAMES[type(msg)]} is {len(data)} bytes, over {MAX_MESSAGE_BYTES}",
            ErrorCode.TOO_LARGE,
        )
    return data


def encode_json(msg: Message) -> str:
    """Encode a message as JSON text (the WebSocket text form; NaN → null, compact separators)."""
    text = json.dumps(
        _to_wire(msg, False), separators=(",", ":"), ensure_ascii=False, allow_nan=False
    )
    if len(text.encode("utf-8")) > MAX_MESSAGE_BYTES:
        raise _bad(
            f"encoded {TYPE_NAMES[type(msg)]} JSON is over {MAX_MESSAGE_BYTES} bytes",
            ErrorCode.TOO_LARGE,
        )
    return text


# ----------------------------------------------------------------------------- decoding


def _wire_type(value: object) -> str:
    if value is None:
        return "nil"
    if isinstance(value, bool):
        return "bool"
    if isinstance(value, bytes):
        return "bin"
    if isinstance(value, list):
        return "array"
    if isinstance(value, dict):
        return "map"
    return type(value).__name__


def _expect(value: object, types: Any, what: str, wire: str) -> None:
    if isinstance(value, bool) or not isinstance(value, types):
        raise _bad(f"{what} must be {wire}, got {_wire_type(value)}")


def _decode_binary_array(value: object, kind: str, what: str) -> np.ndarray[Any, Any]:
    _expect(value, bytes, what, "bin")
    assert isinstance(value, bytes)
    item = _ITEM_BYTES[kind]
    if len(value) % item:
        raise _bad(f"{what} is {len(value)} bytes, not a multiple of {item}")
    if len(value) // item > _MAX_ROWS:
        raise _bad(f"{what} has {len(value) // item} rows, over {_MAX_ROWS}", ErrorCode.TOO_LARGE)
    arr = np.frombuffer(value, dtype=_LE_DTYPE[kind])
    return arr.reshape(-1, 3) if kind == _POINTS else arr


def _json_number(value: object, what: str, *, integer: bool, allow_null: bool) -> float | int:
    if value is None and allow_null:
        return math.nan
    if integer:
        _expect(value, int, what, "an integer")
    else:
        _expect(value, int | float, what, "a number")
        if isinstance(value, int):
            try:
                return float(value)
            except OverflowError:  # an integer literal beyond the float range
                return math.inf if value > 0 else -math.inf
    assert isinstance(value, int | float)
    return value


def _decode_json_array(value: object, kind: str, what: str) -> np.ndarray[Any, Any]:
    _expect(value, list, what, "an array")
    assert isinstance(value, list)
    if len(value) > _MAX_ROWS:
        raise _bad(f"{what} has {len(value)} rows, over {_MAX_ROWS}", ErrorCode.TOO_LARGE)
    integer = kind in (_I32, _U8)
    if kind == _POINTS:
        rows: list[list[float | int]] = []
        for i, row in enumerate(value):
            _expect(row, list, f"{what}[{i}]", "an array of 3 numbers")
            assert isinstance(row, list)
            if len(row) != 3:
                raise _bad(f"{what}[{i}] must have 3 numbers, got {len(row)}")
            rows.append(
                [_json_number(x, f"{what}[{i}]", integer=False, allow_null=True) for x in row]
            )
        return np.array(rows, dtype=np.float64).reshape(-1, 3)
    items = [
        _json_number(x, f"{what}[{i}]", integer=integer, allow_null=not integer)
        for i, x in enumerate(value)
    ]
    if integer:
        if any(not -(2**31) <= int(x) < 2**31 for x in items):
            raise _bad(f"{what} has values outside the int32 range")
        return np.array(items, dtype=np.int64)
    return np.array(items, dtype=np.float64)


def _decode_value(value: object, kind: str, what: str, binary: bool) -> Any:
    if kind == _STR:
        _expect(value, str, what, "a string")
        return value
    if kind == _INT:
        _expect(value, int, what, "an integer")
        return value
    if kind == _BOOL:
        if not isinstance(value, bool):
            raise _bad(f"{what} must be a boolean, got {_wire_type(value)}")
        return value
    if kind == _FLOAT:
        _expect(value, int | float, what, "a number")
        return value
    if kind == _STRS:
        _expect(value, list, what, "an array of strings")
        assert isinstance(value, list)
        for i, s in enumerate(value):
            _expect(s, str, f"{what}[{i}]", "a string")
        return tuple(value)
    if kind in _ITEM_BYTES:
        if binary:
            return _decode_binary_array(value, kind, what)
        return _decode_json_array(value, kind, what)
    if kind in (_SUBJECT_INFOS, _SUBJECT_FRAMES):
        _expect(value, list, what, "an array of maps")
        assert isinstance(value, list)
        if len(value) > MAX_SUBJECTS:
            raise _bad(
                f"{what} has {len(value)} subjects, over {MAX_SUBJECTS}", ErrorCode.TOO_LARGE
            )
        cls: Callable[..., Any] = SubjectInfo if kind == _SUBJECT_INFOS else SubjectFrame
        fields = _SUBJECT_INFO_FIELDS if kind == _SUBJECT_INFOS else _SUBJECT_FRAME_FIELDS
        return tuple(
            cls(**_decode_fields(item, fields, f"{what}[{i}]", binary))
            for i, item in enumerate(value)
        )
    if kind == _VALUES:
        _expect(value, dict, what, "a map")
        assert isinstance(value, dict)
        out: dict[str, Any] = {}
        for key, v in value.items():
            if not isinstance(key, str):
                raise _bad(f"{what} keys must be strings")
            if v is None and not binary:
                out[key] = math.nan
                continue
            _expect(v, int | float, f"{what}[{key!r}]", "a number")
            out[key] = v
        return out
    raise AssertionError(kind)  # pragma: no cover - every kind is handled above


def _decode_fields(
    obj: object, fields: tuple[_Field, ...], what: str, binary: bool
) -> dict[str, Any]:
    _expect(obj, dict, what, "a map")
    assert isinstance(obj, dict)
    known = {f.name for f in fields}
    extra = sorted(str(k) for k in obj if k not in known)
    if extra:
        raise _bad(f"{what} has unknown field(s) {', '.join(map(repr, extra))}")
    kwargs: dict[str, Any] = {}
    for field in fields:
        if field.name not in obj:
            if field.required:
                raise _bad(f"{what} is missing the required field {field.name!r}")
            if field.nullable:
                kwargs[field.name] = None
            continue
        value = obj[field.name]
        if value is None:
            if field.nullable:
                kwargs[field.name] = None
                continue
            raise _bad(f"{what} field {field.name!r} must not be nil/null")
        kwargs[field.name] = _decode_value(
            value, field.kind, f"{what} field {field.name!r}", binary
        )
    return kwargs


def _uint32_of(obj: dict[Any, Any], key: str) -> int | None:
    value = obj.get(key)
    if isinstance(value, int) and not isinstance(value, bool) and 0 <= value <= UINT32_MAX:
        return value
    return None


def _from_wire(obj: object, binary: bool) -> Message:
    if not isinstance(obj, dict):
        raise _bad(f"a message must be a map, got {_wire_type(obj)}", ErrorCode.BAD_MESSAGE)
    try:
        if "v" not in obj:
            raise _bad("message is missing the version field 'v'")
        version = obj["v"]
        _expect(version, int, "field 'v'", "an integer")
        if version != PROTOCOL_VERSION:
            raise _bad(
                f"protocol version {version} is not supported (this peer: {PROTOCOL_VERSION})",
                ErrorCode.UNSUPPORTED_VERSION,
            )
        if "type" not in obj:
            raise _bad("message is missing the field 'type'")
        type_name = obj["type"]
        _expect(type_name, str, "field 'type'", "a string")
        spec = SPEC_BY_TYPE.get(type_name)
        if spec is None:
            raise _bad(f"unknown message type {type_name[:80]!r}", ErrorCode.BAD_MESSAGE)
        body = {k: v for k, v in obj.items() if k not in ("v", "type")}
        kwargs = _decode_fields(body, spec.fields, spec.type_name, binary)
        msg: Message = spec.cls(**kwargs)
        return msg
    except ProtocolError as exc:
        # What the reply needs to say whose message it was: the map's seq, session and id
        # when they are there and of the right wire type (the session may be an invalid name).
        session = obj.get("session")
        raise ProtocolError(
            exc.code,
            exc.message,
            exc.seq if exc.seq is not None else _uint32_of(obj, "seq"),
            session=session if isinstance(session, str) else None,
            request_id=_uint32_of(obj, "id"),
        ) from None


def _pairs_no_duplicates(pairs: list[tuple[Any, Any]]) -> dict[Any, Any]:
    out = dict(pairs)
    if len(out) != len(pairs):
        seen: set[Any] = set()
        dup = next(k for k, _ in pairs if k in seen or seen.add(k))  # type: ignore[func-returns-value]
        raise _bad(f"map has the key {dup!r} more than once")
    return out


# msgpack headers that declare a length: first byte → (what, bytes of the length, limit key).
_LENGTH_HEADERS: dict[int, tuple[str, int, str]] = {
    0xC4: ("bin", 1, "max_bin_len"),
    0xC5: ("bin", 2, "max_bin_len"),
    0xC6: ("bin", 4, "max_bin_len"),
    0xD9: ("str", 1, "max_str_len"),
    0xDA: ("str", 2, "max_str_len"),
    0xDB: ("str", 4, "max_str_len"),
    0xDC: ("array", 2, "max_array_len"),
    0xDD: ("array", 4, "max_array_len"),
    0xDE: ("map", 2, "max_map_len"),
    0xDF: ("map", 4, "max_map_len"),
}
# Fixed-size msgpack items: first byte → bytes after it (ints, floats, fixext with type byte).
_FIXED_SIZES: dict[int, int] = {
    0xCA: 4, 0xCB: 8, 0xCC: 1, 0xCD: 2, 0xCE: 4, 0xCF: 8,
    0xD0: 1, 0xD1: 2, 0xD2: 4, 0xD3: 8, 0xD4: 2, 0xD5: 3, 0xD6: 5, 0xD7: 9, 0xD8: 17,
}  # fmt: skip


class _Stop(Exception):
    """The header walk ends: the data ends or is not a length this protocol allows
    (``over`` is None), or a declared length is over its limit (``over`` says which)."""

    def __init__(self, over: str | None = None) -> None:
        self.over = over


#: Items the header walk looks at before it gives up (it runs only for a rejected message).
_SCAN_ITEMS = 10_000


class _HeaderWalk:
    """Reads msgpack headers without unpacking (or allocating) what they declare."""

    def __init__(self, data: bytes | bytearray | memoryview) -> None:
        self.data = memoryview(data).cast("B")
        self.pos = 0
        self.items = 0

    def _take(self, n: int) -> memoryview:
        if self.pos + n > len(self.data):
            raise _Stop()
        out = self.data[self.pos : self.pos + n]
        self.pos += n
        return out

    def header(self) -> tuple[str, int]:
        """The next item's kind (``scalar``, ``str``, ``bin``, ``array``, ``map``) and its
        declared length (scalars: 0, their bytes already passed)."""
        self.items += 1
        if self.items > _SCAN_ITEMS:
            raise _Stop()
        b = self._take(1)[0]
        if b <= 0x7F or b >= 0xE0 or b in (0xC0, 0xC2, 0xC3):  # fixint, nil, bool
            return "scalar", 0
        if b <= 0x8F:
            return "map", b & 0x0F
        if b <= 0x9F:
            return "array", b & 0x0F
        if b <= 0xBF:
            return "str", b & 0x1F
        if b in _FIXED_SIZES:
            self._take(_FIXED_SIZES[b])
            return "scalar", 0
        header = _LENGTH_HEADERS.get(b)
        if header is None:  # ext types or the unused 0xc1
            raise _Stop()
        kind, width, limit_key = header
        n = int.from_bytes(self._take(width), "big")
        limit = _UNPACK_LIMITS[limit_key]
        if n > limit:
            unit = "items" if kind in ("array", "map") else "bytes"
            raise _Stop(f"a msgpack {kind} declares {n} {unit}, over the limit of {limit}")
        return kind, n

    def skip(self) -> None:
        """Pass one whole item (containers with everything in them)."""
        pending = 1
        while pending:
            pending -= 1
            kind, n = self.header()
            if kind in ("str", "bin"):
                self._take(n)
            elif kind == "array":
                pending += n
            elif kind == "map":
                pending += 2 * n

    def value(self) -> object:
        """The next item if it is a str or an integer (else it is passed and None returned)."""
        start = self.pos
        kind, n = self.header()
        if kind == "str":
            return bytes(self._take(n)).decode("utf-8", "replace")
        if kind == "scalar":
            with contextlib.suppress(Exception):
                value = msgpack.unpackb(self.data[start : self.pos])
                if isinstance(value, int) and not isinstance(value, bool):
                    return value
            return None
        self.pos = start
        self.items -= 1
        self.skip()
        return None


def _scan(data: bytes | bytearray | memoryview) -> tuple[str | None, dict[str, Any]]:
    """For a message msgpack refused: the declared length over its limit, if one comes before
    the data ends, and the top-level ``session``, ``seq`` and ``id`` read before that point."""
    walk = _HeaderWalk(data)
    found: dict[str, Any] = {}
    try:
        kind, n = walk.header()
        if kind != "map":
            walk.pos = 0
            walk.skip()
            return None, found
        for _ in range(n):
            key = walk.value()
            if key in ("session", "seq", "id"):
                found[str(key)] = walk.value()
            else:
                walk.skip()
    except _Stop as stop:
        return stop.over, found
    return None, found


def _refused(message: str, code: ErrorCode, data: bytes | bytearray | memoryview) -> ProtocolError:
    """A ProtocolError for a message msgpack could not unpack, naming its session, seq and id
    when they come before the point where it went wrong (and TOO_LARGE when a declared length
    there is over its limit: msgpack checks that a str or bin is all there first)."""
    over, found = _scan(data)
    if over is not None:
        code, message = ErrorCode.TOO_LARGE, over
    session = found.get("session")
    return ProtocolError(
        code,
        message,
        _uint32_of(found, "seq"),
        session=session if isinstance(session, str) else None,
        request_id=_uint32_of(found, "id"),
    )


def decode(data: bytes | bytearray | memoryview, *, max_bytes: int = MAX_MESSAGE_BYTES) -> Message:
    """Decode one msgpack message, checking its size before unpacking.

    Raises only ProtocolError: TOO_LARGE (over ``max_bytes`` or a limit), BAD_MESSAGE (not
    msgpack, trailing bytes, not a map, unknown type), UNSUPPORTED_VERSION, BAD_FIELD or
    BAD_POINTS (a field is missing, extra, of the wrong type or out of range).
    """
    if not isinstance(data, bytes | bytearray | memoryview):
        raise _bad(f"expected bytes, got {type(data).__name__}", ErrorCode.BAD_MESSAGE)
    size = data.nbytes if isinstance(data, memoryview) else len(data)
    if size > max_bytes:
        message = f"message is {size} bytes, over the limit of {max_bytes}"
        error = _refused(message, ErrorCode.TOO_LARGE, data)
        raise ProtocolError(  # the message's own size is what is wrong
            ErrorCode.TOO_LARGE,
            message,
            error.seq,
            session=error.session,
            request_id=error.request_id,
        )
    if size == 0:
        raise _bad("empty message", ErrorCode.BAD_MESSAGE)
    try:
        obj = msgpack.unpackb(
            data,
            raw=False,
            strict_map_key=True,
            use_list=True,
            object_pairs_hook=_pairs_no_duplicates,
            **_UNPACK_LIMITS,
        )
    except ProtocolError as exc:  # a key given twice
        raise _refused(exc.message, exc.code, data) from None
    except msgpack.ExtraData as exc:
        raise _refused("trailing bytes after the message", ErrorCode.BAD_MESSAGE, data) from exc
    except ValueError as exc:
        text = str(exc)
        if "max_ext_len" in text:
            message, code = "msgpack ext types are not used by this protocol", ErrorCode.BAD_MESSAGE
        elif "exceeds max" in text:
            message, code = (
                f"a length in the message is over its limit ({text})",
                ErrorCode.TOO_LARGE,
            )
        elif "incomplete" in text:
            message, code = "truncated msgpack message", ErrorCode.BAD_MESSAGE
        else:
            message, code = f"not a valid msgpack message ({text})", ErrorCode.BAD_MESSAGE
        raise _refused(message, code, data) from exc
    except Exception as exc:  # StackError, FormatError, UnicodeDecodeError, ...
        raise _bad(
            f"not a valid msgpack message ({type(exc).__name__}: {exc})", ErrorCode.BAD_MESSAGE
        ) from exc
    return _from_wire(obj, True)


def decode_datagram(data: bytes | bytearray | memoryview) -> Frame:
    """Decode one UDP datagram: a msgpack ``frame`` of at most MAX_DATAGRAM_BYTES.

    Any other message type raises ProtocolError NOT_ALLOWED (only frames travel over UDP).
    """
    msg = decode(data, max_bytes=MAX_DATAGRAM_BYTES)
    if not isinstance(msg, Frame):
        raise _bad(
            f"only frame messages are accepted over UDP, got {TYPE_NAMES[type(msg)]}",
            ErrorCode.NOT_ALLOWED,
        )
    return msg


def _reject_constant(name: str) -> Any:
    raise _bad(f"JSON constant {name} is not allowed (write NaN as null)", ErrorCode.BAD_MESSAGE)


def decode_json(text: str | bytes, *, max_bytes: int = MAX_MESSAGE_BYTES) -> Message:
    """Decode one JSON text message (WebSocket text frame) with the same checks as :func:`decode`.

    ``max_bytes`` bounds the UTF-8 size, checked before parsing.
    """
    if isinstance(text, bytes | bytearray):
        if len(text) > max_bytes:
            raise _bad(
                f"message is {len(text)} bytes, over the limit of {max_bytes}", ErrorCode.TOO_LARGE
            )
        try:
            text = bytes(text).decode("utf-8")
        except UnicodeDecodeError as exc:
            raise _bad("JSON message is not valid UTF-8", ErrorCode.BAD_MESSAGE) from exc
    if not isinstance(text, str):
        raise _bad(f"expected str, got {type(text).__name__}", ErrorCode.BAD_MESSAGE)
    if len(text) > max_bytes or (
        len(text) * 4 > max_bytes and len(text.encode("utf-8", "surrogatepass")) > max_bytes
    ):
        raise _bad(f"message is over the limit of {max_bytes} bytes", ErrorCode.TOO_LARGE)
    try:
        obj = json.loads(
            text, parse_constant=_reject_constant, object_pairs_hook=_pairs_no_duplicates
        )
    except ProtocolError:
        raise
    except RecursionError as exc:
        raise _bad("JSON message is nested too deeply", ErrorCode.BAD_MESSAGE) from exc
    except Exception as exc:  # JSONDecodeError, ValueError (huge int literals), ...
        raise _bad(f"not a valid JSON message ({exc})", ErrorCode.BAD_MESSAGE) from exc
    return _from_wire(obj, False)

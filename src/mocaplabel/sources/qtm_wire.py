"""The pieces of QTM's RT protocol the QTM source adds to ``qtm-rt``: the source URL, the rate
in the parameter XML, and a protocol that skips a packet that does not parse.

qtm-rt parses every packet it receives inside ``data_received``, where one exception would
end the connection; :class:`GuardedProtocol` hands it one whole packet at a time instead and
reports what does not parse. No sockets here.
"""

from __future__ import annotations

import asyncio
import xml.etree.ElementTree as ET
from collections.abc import Callable
from typing import Any
from urllib.parse import urlsplit

from qtm_rt.packet import RTheader
from qtm_rt.protocol import QTMProtocol
from qtm_rt.receiver import Receiver

from mocaplabel.errors import ConfigError, SourceError

#: QTM's RT port for little-endian clients (QTM's own default).
DEFAULT_PORT = 22223
#: RT protocol versions this adapter speaks, newest first (the ``3dnolabels`` layout is the
#: same in all of them).
PROTOCOL_VERSIONS: tuple[str, ...] = ("1.25", "1.24", "1.23", "1.22", "1.21", "1.20")
#: The QTM component streamed: unlabeled 3D points with their ids.
COMPONENT = "3dnolabels"
#: Largest RT packet accepted (bytes); a header announcing more breaks the framing.
MAX_PACKET_BYTES = 16 * 2**20
#: Largest parameter XML accepted (bytes).
MAX_XML_BYTES = 4 * 2**20


def parse_qtm_url(url: str) -> tuple[str, int]:
    """``qtm://HOST[:PORT]`` as (host, port); port 22223 when not given."""
    parts = urlsplit(url)
    try:
        port = parts.port
    except ValueError:
        port = -1
    if parts.scheme != "qtm" or not parts.hostname or port == -1 or parts.path not in ("", "/"):
        raise ConfigError(f"a QTM source is qtm://HOST[:PORT] (port {DEFAULT_PORT}), got {url!r}")
    return parts.hostname, DEFAULT_PORT if port is None else port


def rate_from_parameters(xml: bytes) -> float:
    """The capture rate (Hz) in QTM's parameter XML (``General/Frequency``)."""
    if len(xml) > MAX_XML_BYTES:
        raise SourceError(f"QTM's parameter XML is {len(xml)} bytes, over {MAX_XML_BYTES}")
    try:
        node = ET.fromstring(xml).find("General/Frequency")
        rate = float(node.text or "") if node is not None else float("nan")
    except (ET.ParseError, ValueError) as exc:
        raise SourceError(f"QTM's parameter XML has no readable General/Frequency: {exc}") from exc
    if not 0 < rate < 1e6:
        raise SourceError(f"QTM's parameter XML gives no usable General/Frequency ({rate})")
    return rate


class GuardedProtocol(QTMProtocol):  # type: ignore[misc]  # qtm-rt has no type hints
    """qtm-rt's protocol, fed one whole packet at a time so that one packet that does not
    parse is skipped (and reported) instead of ending the connection; a header whose size
    breaks the framing closes the connection (it cannot be re-synchronised)."""

    _receiver: Receiver  # set by QTMProtocol.__init__, as are the next two
    _handlers: dict[Any, Any]
    transport: asyncio.Transport | None

    def __init__(self, *, on_malformed: Callable[[str], None], **kw: Any) -> None:
        super().__init__(**kw)
        self._on_malformed = on_malformed
        self._buffer = b""

    def data_received(self, data: bytes) -> None:
        buf = self._buffer + data
        while len(buf) >= RTheader.size:
            size, _ = RTheader.unpack_from(buf, 0)
            if not RTheader.size <= size <= MAX_PACKET_BYTES:
                self._on_malformed(f"a packet header gives {size} bytes: the stream is broken")
                self._buffer = b""
                if self.transport is not None:
                    self.transport.close()
                return
            if len(buf) < size:
                break
            packet, buf = buf[:size], buf[size:]
            try:
                self._receiver.data_received(packet)
            except Exception as exc:  # qtm-rt raises struct.error, ValueError, KeyError ...
                self._receiver = Receiver(self._handlers)  # drop its copy of the bad packet
                self._on_malformed(f"{type(exc).__name__}: {exc}")
        self._buffer = buf

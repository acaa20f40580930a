"""OSC output: every labeled frame, as docs/design.md §3's bundles, to each configured
``host:port``.

The datagrams are built by :class:`mocaplabel.protocol.osc.OscEncoder` (one per session, so
address templates are cached; python-osc builders, split to the profile's size, in the chosen
axis/unit preset) and sent from a non-blocking UDP
socket: a full socket buffer or an unreachable target costs a counted drop, never a wait.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import socket
from dataclasses import dataclass

from mocaplabel.errors import ConfigError, MocapLabelError
from mocaplabel.protocol.messages import LabeledFrame, SubjectInfo
from mocaplabel.protocol.osc import OscEncoder
from mocaplabel.server.config import parse_target
from mocaplabel.server.logs import RateLimitedLog

log = logging.getLogger("mocaplabel.server.osc")


@dataclass
class _Target:
    text: str
    address: tuple[str, int] | tuple[str, int, int, int]
    sock: socket.socket


class OscPublisher:
    """Sends labeled frames over OSC to ``targets`` (``"host:port"`` strings).

    ``preset``: ``unity``, ``unreal`` or ``raw``; ``profile``: largest datagram in bytes;
    ``include_unlabeled``: send the packed unlabeled points. Counters: ``datagrams_sent``,
    ``send_errors``, ``frames_failed`` (frames that could not be built).
    """

    def __init__(
        self,
        targets: tuple[str, ...],
        *,
        preset: str = "raw",
        profile: int = 1472,
        include_unlabeled: bool = True,
        error_log_interval: float = 5.0,
    ) -> None:
        self.targets = targets
        self.preset = preset
        self.profile = profile
        self.include_unlabeled = include_unlabeled
        self._targets: list[_Target] = []
        self._encoders: dict[str, OscEncoder] = {}
        self.datagrams_sent = 0
        self.send_errors = 0
        self.frames_failed = 0
        self._errors = RateLimitedLog(log, error_log_interval)

    async def start(self) -> None:
        """Resolve the targets and open one non-blocking UDP socket per target."""
        loop = asyncio.get_running_loop()
        for text in self.targets:
            host, port = parse_target(text)
            try:
                infos = await loop.getaddrinfo(host, port, type=socket.SOCK_DGRAM)
            except OSError as exc:
                self.close()
                raise ConfigError(f"cannot resolve OSC target {text!r}: {exc}") from exc
            family, _, proto, _, address = infos[0]
            sock = socket.socket(family, socket.SOCK_DGRAM, proto)
            sock.setblocking(False)
            self._targets.append(_Target(text, address, sock))  # type: ignore[arg-type]
        if self._targets:
            log.info(
                "OSC output to %s (%s preset, %d-byte datagrams)",
                ", ".join(self.targets),
                self.preset,
                self.profile,
            )

    def publish(
        self, frame: LabeledFrame, units: str, subjects: tuple[SubjectInfo, ...], up: str = "z"
    ) -> None:
        """Send one labeled frame to every target (``units``: the session's; ``subjects``: its
        marker names, from which the addresses are made; ``up``: the capture's up axis)."""
        if not self._targets:
            return
        try:
            encoder = self._encoders.get(frame.session)
            if encoder is None:
                encoder = self._encoders[frame.session] = OscEncoder(
                    subjects,
                    preset=self.preset,  # type: ignore[arg-type]  # checked by ServerConfig
                    units=units,
                    up=up,
                    profile=self.profile,
                    include_unlabeled=self.include_unlabeled,
                )
            datagrams = encoder.datagrams(frame)
        except MocapLabelError as exc:
            self.frames_failed += 1
            self._errors.warning(
                "session %s: cannot build OSC for frame %d: %s", frame.session, frame.seq, exc
            )
            return
        for target in self._targets:
            for data in datagrams:
                try:
                    target.sock.sendto(data, target.address)
                except OSError as exc:  # buffer full, target unreachable (ICMP), ...
                    self.send_errors += 1
                    self._errors.warning("OSC send to %s failed: %s", target.text, exc)
                else:
                    self.datagrams_sent += 1

    def forget(self, session: str) -> None:
        """Drop the cached encoder of a closed session."""
        self._encoders.pop(session, None)

    def close(self) -> None:
        for target in self._targets:
            with contextlib.suppress(OSError):
                target.sock.close()
        self._targets.clear()

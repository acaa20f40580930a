"""Who may open what: per-client limits on connections and sessions, and the admission of
realtime sessions by the machine's cores.

**Clients.** A client is the peer's IP address (:func:`client_of`). Every process on the
server's machine is the same client (127.0.0.1 or ::1): the port tells connections apart, not
programs, and a local program can open as many ports as it likes. So the per-client limits
(``max_connections_per_client``, ``max_sessions_per_client``) keep one remote host from taking
every slot of a server that listens beyond loopback, and bound the local tools together; their
defaults, half of the server's limits, leave room for other hosts and are more than one
studio's local tools use. A session counts against the client whose connection opened it for
as long as it is open, whether that connection is still there or not.

**Realtime admission.** A realtime session must label each frame within its frame interval, or
frames are skipped; one labeling worker per session uses at most about one core, and the
sessions share the machine's cores with the server and the identification processes. Each
session needs ``rate × CPU time per frame`` cores. A session's CPU time per frame is measured
(:class:`CpuMeter`) on its labeling worker and identification process, from the operating
system's CPU counters (``psutil``), over the last :data:`WINDOW_S` seconds, once it has
labeled :data:`MIN_FRAMES` frames there: CPU time, not wall time, so a busy machine does not
inflate it. A session not measured yet (opening, or fed slowly) is estimated: its subjects
times the CPU time per subject per frame measured on the sessions of the same labeler so far,
else ``realtime_subject_ms``. A lossless session has no rate to keep up with: it needs what its
processes used over the window (a replay as fast as it can takes a core). An ``open`` of a
realtime session is refused when its need added to the others' exceeds ``realtime_cores``
(:func:`usable_cores`: by default every core this process may run on but one, left to the
server's own loop, the identification work and the system, and at least half of them).
Lossless sessions are never refused for cores: they label as fast as what is left lets them.
"""

from __future__ import annotations

import ipaddress
import os
import time
import weakref
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import psutil

from mocaplabel.protocol.messages import Open, split_label
from mocaplabel.server.config import ServerConfig
from mocaplabel.server.session import Session

#: Seconds of CPU samples a session's measure is taken over.
WINDOW_S = 10.0
#: Frames a session must have labeled within the window for its CPU time per frame to count.
MIN_FRAMES = 30
#: Weight of the newest measure in each labeler's CPU time per subject (exponential average).
LEARN_WEIGHT = 0.2
#: Names of the sessions listed in a refusal (the rest are counted).
NAMES_LISTED = 5


def client_of(remote_address: Any) -> str:
    """The client a connection comes from: its peer's IP address (an IPv4-mapped IPv6 address
    as IPv4), or ``"unknown"`` when the transport does not say."""
    if not isinstance(remote_address, tuple) or not remote_address:
        return "unknown"
    host = str(remote_address[0])
    try:
        address = ipaddress.ip_address(host.split("%", 1)[0])
    except ValueError:
        return host
    if isinstance(address, ipaddress.IPv6Address) and address.ipv4_mapped is not None:
        return str(address.ipv4_mapped)
    return str(address)


def machine_cores() -> int:
    """The cores this process may run on (its CPU affinity where the OS has one)."""
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return max(1, os.cpu_count() or 1)


def usable_cores(setting: float, cores: int) -> float:
    """The cores realtime sessions may keep busy: ``setting``, or when it is 0 every one of
    ``cores`` but one, and at least half of them."""
    return setting if setting > 0 else max(cores - 1.0, cores / 2.0)


def open_subjects(msg: Open) -> int:
    """The subjects an ``open`` asks to label: those its labels name, or each model ``count``
    times."""
    if msg.labels:
        return len({split_label(label)[0] for label in msg.labels})
    return len(msg.models) * msg.count


def _cpu_seconds(process: psutil.Process) -> float | None:
    try:
        times = process.cpu_times()
    except (psutil.Error, OSError):
        return None
    return float(times.user + times.system)


class CpuMeter:
    """The CPU time of one session's processes (labeling worker, identification process) per
    frame labeled, and per second, over the last :data:`WINDOW_S` seconds of samples."""

    def __init__(self) -> None:
        self._samples: deque[tuple[float, float, int]] = deque()  # (time, cpu s, labeled)
        self._processes: dict[int, psutil.Process] = {}

    def sample(self, now: float, pids: Iterable[int | None], labeled: int) -> None:
        """Read the processes' CPU counters. A process that changed (a restart) starts the
        window again: its counters begin at zero."""
        wanted = {pid for pid in pids if pid}
        if wanted != set(self._processes):
            self._samples.clear()
            self._processes = {}
            for pid in wanted:
                try:
                    self._processes[pid] = psutil.Process(pid)
                except (psutil.Error, OSError):
                    continue
        total = 0.0
        for process in self._processes.values():
            cpu = _cpu_seconds(process)
            if cpu is None:  # it is gone: the next sample sees other pids, or none
                self._samples.clear()
                return
            total += cpu
        if not self._processes:
            return
        self._samples.append((now, total, labeled))
        while len(self._samples) > 2 and now - self._samples[1][0] >= WINDOW_S:
            self._samples.popleft()

    def frame_ms(self) -> float | None:
        """CPU milliseconds per labeled frame over the window (None: too few frames)."""
        if len(self._samples) < 2:
            return None
        (_, cpu0, n0), (_, cpu1, n1) = self._samples[0], self._samples[-1]
        if n1 - n0 < MIN_FRAMES:
            return None
        return 1e3 * max(0.0, cpu1 - cpu0) / (n1 - n0)

    def busy(self) -> float | None:
        """Cores used over the window (None: fewer than two samples)."""
        if len(self._samples) < 2:
            return None
        (t0, cpu0, _), (t1, cpu1, _) = self._samples[0], self._samples[-1]
        return max(0.0, cpu1 - cpu0) / (t1 - t0) if t1 > t0 else None


@dataclass(frozen=True)
class Need:
    """The cores a session needs, and how that was found: ``frame_ms`` CPU milliseconds per
    frame (NaN for a lossless session, counted by what it used), ``how`` in words."""

    cores: float
    frame_ms: float
    how: str


class Admission:
    """Per-client counts and realtime admission for one server (see the module docstring).

    :meth:`connection_refusal` and :meth:`open_refusal` return the refusal's message, or None;
    :meth:`opened` records who opened a session; :meth:`sample` (about once a second) reads the
    sessions' CPU counters."""

    def __init__(self, config: ServerConfig, cores: int | None = None) -> None:
        self._config = config
        self.cores = cores if cores is not None else machine_cores()
        #: the cores realtime sessions may keep busy together
        self.capacity = usable_cores(config.realtime_cores, self.cores)
        self._clients: weakref.WeakKeyDictionary[Session, str] = weakref.WeakKeyDictionary()
        self._meters: weakref.WeakKeyDictionary[Session, CpuMeter] = weakref.WeakKeyDictionary()
        #: labeler name → CPU ms per subject per frame measured on its sessions
        self.subject_ms: dict[str, float] = {}

    # ------------------------------------------------------------------ per client -------------
    def connection_refusal(self, client: str, connections: int) -> str | None:
        """Why a new connection of ``client``, which has ``connections`` already, is refused."""
        limit = self._config.max_connections_per_client
        if connections < limit:
            return None
        return (
            f"too many connections from {client} (limit {limit} per client, "
            "max_connections_per_client; every process on one machine is one client)"
        )

    def opened(self, session: Session, client: str) -> None:
        """``client`` opened ``session`` (it counts against it while it is open)."""
        self._clients[session] = client
        self._meters[session] = CpuMeter()

    def client(self, session: Session) -> str | None:
        """The client that opened ``session``."""
        return self._clients.get(session)

    def open_refusal(self, msg: Open, client: str, sessions: Iterable[Session]) -> str | None:
        """Why ``client`` may not open ``msg``'s session beside ``sessions`` (those open and
        opening), or None."""
        running = list(sessions)
        limit = self._config.max_sessions_per_client
        mine = sum(1 for s in running if self._clients.get(s) == client)
        if mine >= limit:
            return (
                f"too many sessions opened from {client} ({mine} open; limit {limit} per "
                "client, max_sessions_per_client; every process on one machine is one client)"
            )
        if msg.mode != "realtime":
            return None
        need = self.estimate(msg.labeler, open_subjects(msg), msg.rate)
        needs = [(s, self.need(s)) for s in running]
        used = sum(n.cores for _, n in needs)
        if used + need.cores <= self.capacity:
            return None
        return self._cores_refusal(msg, need, needs, used)

    # ------------------------------------------------------------------ cores ------------------
    def estimate(self, labeler: str, subjects: int, rate: float) -> Need:
        """The need of a session not measured yet."""
        per_subject = self.subject_ms.get(labeler)
        how = f"as measured on the sessions of labeler {labeler!r} here"
        if per_subject is None:
            per_subject = self._config.realtime_subject_ms
            how = f"realtime_subject_ms, no session of labeler {labeler!r} measured yet"
        frame_ms = per_subject * max(subjects, 1)
        return Need(
            rate * frame_ms / 1e3,
            frame_ms,
            f"{subjects} subjects × {per_subject:.2f} ms per subject, {how}",
        )

    def need(self, session: Session) -> Need:
        """The cores ``session`` needs now (module docstring)."""
        meter = self._meters.get(session)
        if session.mode == "lossless":
            busy = meter.busy() if meter is not None else None
            return Need(busy or 0.0, float("nan"), "lossless: the cores it used lately")
        frame_ms = meter.frame_ms() if meter is not None else None
        if frame_ms is None:
            subjects = len(session.subjects) or open_subjects(session.open_msg)
            return self.estimate(session.open_msg.labeler, subjects, session.rate)
        return Need(session.rate * frame_ms / 1e3, frame_ms, "measured")

    def sample(self, sessions: Iterable[Session], now: float | None = None) -> None:
        """Read each open session's CPU counters; learn each labeler's CPU time per subject."""
        now = time.monotonic() if now is None else now
        for session in sessions:
            meter = self._meters.get(session)
            if meter is None or session.state != "open":
                continue
            meter.sample(now, (session.worker_pid, session.identify_pid), session.frames_labeled)
            frame_ms = meter.frame_ms()
            if frame_ms is None or not session.subjects:
                continue
            per_subject = frame_ms / len(session.subjects)
            labeler = session.open_msg.labeler
            old = self.subject_ms.get(labeler)
            self.subject_ms[labeler] = (
                per_subject if old is None else old + LEARN_WEIGHT * (per_subject - old)
            )

    def _cores_refusal(
        self, msg: Open, need: Need, needs: list[tuple[Session, Need]], used: float
    ) -> str:
        busy = [(s, n) for s, n in needs if n.cores > 0]
        names = ", ".join(
            f"{s.name!r} {n.cores:.2f}" for s, n in sorted(busy, key=lambda sn: -sn[1].cores)
        )
        if len(busy) > NAMES_LISTED:
            listed = names.split(", ")[:NAMES_LISTED]
            names = ", ".join(listed) + f" and {len(busy) - NAMES_LISTED} more"
        setting = (
            f"realtime_cores = {self._config.realtime_cores:g}"
            if self._config.realtime_cores > 0
            else f"realtime_cores = 0: all {self.cores} cores this server may use but one"
        )
        running = (
            f"the {len(busy)} sessions running need {used:.2f} ({names})"
            if busy
            else "no session running needs any"
        )
        return (
            f"the cores cannot label realtime session {msg.session!r} in time: it needs about "
            f"{need.cores:.2f} cores ({msg.rate:g} Hz × {need.frame_ms:.2f} ms of CPU per "
            f"frame: {need.how}); of the {self.capacity:.2f} cores realtime labeling may use "
            f"({setting}), {running}; close a session, lower the rate, open it lossless, or "
            "raise realtime_cores"
        )

"""The UDP ingest socket's kernel side: its receive buffer, and the datagrams the kernel dropped.

A datagram that arrives while the socket's receive buffer is full is dropped by the kernel
before the server sees it: nothing in the server can count it, only the kernel. A large buffer
absorbs bursts (the event loop busy for a moment, a backlog of frames sent at once);
:func:`set_receive_buffer` asks for one and returns what the kernel granted. On Linux the
kernel caps the request at ``net.core.rmem_max`` (``sysctl -w net.core.rmem_max=BYTES`` raises
it) and reports twice the size asked for, its bookkeeping included (``socket(7)``).
:func:`kernel_drops` reads the socket's drop counter where the operating system gives it
(Linux: the ``drops`` column of ``/proc/net/udp`` and ``/proc/net/udp6``, found by the socket's
inode); elsewhere it is None.
"""

from __future__ import annotations

import logging
import os
import socket
from pathlib import Path

log = logging.getLogger("mocaplabel.server.udp")

#: Where Linux lists its UDP sockets (one line each: ... inode ref pointer drops).
PROC_NET_UDP = (Path("/proc/net/udp"), Path("/proc/net/udp6"))
_INODE, _DROPS = 9, 12  # columns of a /proc/net/udp line


def set_receive_buffer(sock: socket.socket, size: int) -> int:
    """Ask for a receive buffer of ``size`` bytes on ``sock``; return the size the kernel
    reports afterwards (``SO_RCVBUF``; on Linux twice what it grants to data). A refusal
    (an OSError) leaves the buffer as it was, and its size is returned."""
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, size)
    except OSError as exc:
        log.warning("UDP receive buffer of %d bytes refused: %s", size, exc)
    return int(sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF))


def kernel_drops(sock: socket.socket) -> int | None:
    """Datagrams the kernel dropped on ``sock`` since it was created (its receive buffer was
    full), or None where the operating system does not say (not Linux, no ``/proc``)."""
    try:
        inode = os.fstat(sock.fileno()).st_ino
    except (OSError, ValueError):  # closed
        return None
    wanted = str(inode)
    for table in PROC_NET_UDP:
        try:
            lines = table.read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            cols = line.split()
            if len(cols) > _DROPS and cols[_INODE] == wanted:
                try:
                    return int(cols[_DROPS])
                except ValueError:
                    return None
    return None

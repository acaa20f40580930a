"""The fuzzers' kept inputs (fuzz/corpus seeds, fuzz/crashes regressions) run clean, no atheris.

Every crash the fuzzers found stays in ``fuzz/crashes/TARGET/``; replaying it through its target
must give a decoded input or a documented error. Replayed in a child process with its memory
capped, since some of these inputs once crashed the C3D library or made it allocate gigabytes.
"""

from __future__ import annotations

import resource
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _cap_memory() -> None:
    resource.setrlimit(resource.RLIMIT_AS, (4 << 30, 4 << 30))


def test_seeds_and_kept_crashes_replay_clean() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "fuzz.replay"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
        preexec_fn=_cap_memory,
        check=False,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "0 problems" in proc.stdout


def test_targets_catch_what_they_must() -> None:
    """A target lets its documented error through and reports anything else as a crash."""
    from fuzz.targets import TARGETS, Target, run_one

    from mocaplabel.errors import ProtocolError

    assert run_one(TARGETS["msgpack"], b"\xc1") is None  # not msgpack: ProtocolError, allowed
    assert run_one(TARGETS["json"], b'{"v": 1, "type": "frame"') is None
    assert run_one(TARGETS["datagram"], b"") is None
    assert run_one(TARGETS["stream"], b"\x02MLSTREAM") is None
    assert run_one(TARGETS["recording"], b"\x02\x50") is None
    assert run_one(TARGETS["model"], b"[[[[") is None

    def broken(data: bytes) -> None:
        raise KeyError(data)

    crash = run_one(Target("broken", broken, (ProtocolError,), 16, ""), b"x")
    assert isinstance(crash, KeyError)

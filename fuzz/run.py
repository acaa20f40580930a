"""Run the fuzz targets with atheris (libFuzzer) for a bounded time.

    python -m fuzz.run all --seconds 60        # each target in turn, 60 s each (make fuzz)
    python -m fuzz.run msgpack json --seconds 600   # these targets
    python -m fuzz.run msgpack -- -jobs=2      # extra libFuzzer flags after --

A target runs in a process of its own with mocaplabel instrumented for coverage
(``atheris.instrument_imports``). It starts from the committed seeds (``fuzz/corpus/TARGET``)
and the crashes kept before (``fuzz/crashes/TARGET``) and grows a working corpus in
``.fuzz/TARGET/corpus`` (not committed) that later runs start from too.

A crash (an exception the target does not allow, or a broken invariant) is written to
``fuzz/crashes/TARGET/crash-SHA1`` with its traceback printed, once per distinct place
(exception type and the innermost mocaplabel line), and the run goes on to find others.
libFuzzer's own findings (an input slower than ``--timeout`` seconds, over ``--rss-mb`` MB, or
a native crash) land in ``.fuzz/TARGET/`` (``timeout-*``, ``oom-*``, ``crash-*``) and stop
that target. The crash files in ``fuzz/crashes`` are regression tests:
``tests/test_fuzz_corpus.py`` replays each, so a crash stays fixed. Exit status 1 when any
target found anything new.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
import traceback
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SEEDS = ROOT / "fuzz" / "corpus"
CRASHES = ROOT / "fuzz" / "crashes"
WORK = ROOT / ".fuzz"
_ARTIFACTS = ("crash-", "timeout-", "oom-", "leak-", "slow-unit-")


def _place(exc: BaseException) -> str:
    """Where a crash happened: the exception type and the innermost mocaplabel (or fuzz) line."""
    frames = traceback.extract_tb(exc.__traceback__)
    ours = [f for f in frames if "mocaplabel" in f.filename or "/fuzz/" in f.filename]
    last = (ours or frames)[-1] if frames else None
    where = f"{Path(last.filename).name}:{last.lineno}" if last else "?"
    return f"{type(exc).__name__} at {where}"


def fuzz_one(name: str, libfuzzer_args: list[str]) -> None:
    """Fuzz target ``name`` in this process (never returns: libFuzzer exits)."""
    import atheris

    with atheris.instrument_imports(include=["mocaplabel", "fuzz.targets"]):
        # Everything the targets import lazily is imported here, to be instrumented.
        import mocaplabel.client.recover
        import mocaplabel.client.replay
        import mocaplabel.core.model
        import mocaplabel.io
        import mocaplabel.io.recover
        import mocaplabel.server.recorder  # noqa: F401
        from fuzz import targets

    target = targets.TARGETS[name]
    targets.quiet_logs()
    # As in the test suite (pyproject.toml): a RuntimeWarning from mocaplabel is a crash.
    warnings.filterwarnings("error", category=RuntimeWarning, module=r"mocaplabel\.")
    crashes = CRASHES / name
    seen: set[str] = set()

    def test_one_input(data: bytes) -> None:
        exc = targets.run_one(target, data)
        if exc is None:
            return
        place = _place(exc)
        if place in seen:
            return
        seen.add(place)
        crashes.mkdir(parents=True, exist_ok=True)
        path = crashes / f"crash-{hashlib.sha1(data).hexdigest()}"
        path.write_bytes(data)
        text = "".join(traceback.format_exception(exc))
        print(f"\n=== NEW CRASH {name}: {place} -> {path}\n{text}", file=sys.stderr, flush=True)

    work = WORK / name
    corpus = work / "corpus"
    corpus.mkdir(parents=True, exist_ok=True)
    dirs = [str(corpus), str(SEEDS / name)] + ([str(crashes)] if crashes.is_dir() else [])
    argv = [sys.argv[0], f"-max_len={target.max_len}", f"-artifact_prefix={work}/"]
    if target.dictionary:
        argv.append(f"-dict={ROOT / 'fuzz' / 'dicts' / target.dictionary}.dict")
    atheris.Setup(argv + libfuzzer_args + dirs, test_one_input)
    atheris.Fuzz()


def _artifacts(name: str) -> set[Path]:
    found = set((CRASHES / name).iterdir()) if (CRASHES / name).is_dir() else set()
    work = WORK / name
    if work.is_dir():
        found |= {p for p in work.iterdir() if p.name.startswith(_ARTIFACTS)}
    return found


def run_target(
    name: str, seconds: int, timeout: int, rss_mb: int, extra: list[str]
) -> dict[str, str]:
    """Fuzz ``name`` in a child process for ``seconds``; a summary row."""
    before = _artifacts(name)
    log = WORK / name / "log.txt"
    log.parent.mkdir(parents=True, exist_ok=True)
    flags = [f"-max_total_time={seconds}", f"-timeout={timeout}", f"-rss_limit_mb={rss_mb}",
             "-print_final_stats=1"]  # fmt: skip
    cmd = [sys.executable, "-m", "fuzz.run", name, "--child", "--", *flags, *extra]
    shm = Path("/dev/shm")
    scratch = tempfile.mkdtemp(prefix="mocaplabel-fuzz-", dir=shm if shm.is_dir() else None)
    env = {**os.environ, "MOCAPLABEL_FUZZ_SCRATCH": scratch}
    t0 = time.monotonic()
    try:
        with open(log, "w") as out:
            proc = subprocess.run(
                cmd, cwd=ROOT, env=env, stdout=out, stderr=subprocess.STDOUT, check=False
            )
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    wall = time.monotonic() - t0
    text = log.read_text(errors="replace")
    for block in re.findall(r"=== NEW CRASH.*?(?=\n#|\n===|\Z)", text, re.S):
        print(block.strip(), file=sys.stderr)
    new = sorted(_artifacts(name) - before)
    execs = re.findall(r"stat::number_of_executed_units:\s*(\d+)", text)
    cov = re.findall(r"cov: (\d+) ft: (\d+) corp: (\d+)", text)
    return {
        "target": name,
        "seconds": f"{wall:.0f}",
        "execs": execs[-1] if execs else "?",
        "cov/ft/corpus": "/".join(cov[-1]) if cov else "?",
        "exit": str(proc.returncode),
        "new": ", ".join(str(p.relative_to(ROOT)) for p in new) or "none",
    }


def main(argv: list[str] | None = None) -> int:
    words = sys.argv[1:] if argv is None else argv
    extra = words[words.index("--") + 1 :] if "--" in words else []
    words = words[: words.index("--")] if "--" in words else words
    if "--child" in words:  # before anything imports mocaplabel, which must be instrumented
        fuzz_one(words[0], extra)
        return 0
    from fuzz.targets import TARGETS

    parser = argparse.ArgumentParser(
        description=(__doc__ or "").split("\n\n")[0], epilog="extra libFuzzer flags go after --"
    )
    parser.add_argument(
        "targets", nargs="+", choices=[*TARGETS, "all"], help="targets, or all (in turn)"
    )
    parser.add_argument("--seconds", type=int, default=60, help="per target (default 60)")
    parser.add_argument("--timeout", type=int, default=20, help="slowest input allowed, s")
    parser.add_argument("--rss-mb", type=int, default=2048, help="memory allowed, MB")
    args = parser.parse_args(words)
    names = list(TARGETS) if "all" in args.targets else list(dict.fromkeys(args.targets))
    rows = [run_target(n, args.seconds, args.timeout, args.rss_mb, extra) for n in names]
    for row in rows:
        print("  ".join(f"{k}={v}" for k, v in row.items()), flush=True)
    found = [r for r in rows if r["new"] != "none"]
    if found:
        print(f"{len(found)} target(s) found new crashes: see above and {CRASHES}", file=sys.stderr)
    return 1 if found else 0


if __name__ == "__main__":
    sys.exit(main())

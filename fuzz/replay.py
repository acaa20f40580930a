"""Replay the seed corpus and the kept crashes through every target, without atheris.

``python -m fuzz.replay`` prints one line per input that crashes (or per seed that is refused:
a seed must be a valid input) and exits 1 if there is any; ``tests/test_fuzz_corpus.py`` runs
it. Each input runs as the fuzzer runs it (:func:`fuzz.targets.run_one`, RuntimeWarnings from
mocaplabel as errors).
"""

from __future__ import annotations

import sys
import warnings
from pathlib import Path

from fuzz.targets import TARGETS, quiet_logs, run_one

ROOT = Path(__file__).resolve().parent
SEEDS = ROOT / "corpus"
CRASHES = ROOT / "crashes"


def _files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.is_file()) if folder.is_dir() else []


def problems() -> list[str]:
    """What is wrong with the kept inputs: one line each (none when all is well)."""
    out: list[str] = []
    for name, target in TARGETS.items():
        for path in _files(SEEDS / name):
            data = path.read_bytes()
            exc = run_one(target, data)
            if exc is None and target.allowed:
                try:
                    target.run(data)
                except target.allowed as refused:
                    exc = refused
            if exc is not None:
                out.append(f"seed {name}/{path.name}: {type(exc).__name__}: {exc}")
        for path in _files(CRASHES / name):
            exc = run_one(target, path.read_bytes())
            if exc is not None:
                out.append(f"crash {name}/{path.name}: {type(exc).__name__}: {exc}")
    return out


def main() -> int:
    quiet_logs()
    warnings.filterwarnings("error", category=RuntimeWarning, module=r"mocaplabel\.")
    found = problems()
    for line in found:
        print(line)
    counts = {n: len(_files(SEEDS / n)) + len(_files(CRASHES / n)) for n in TARGETS}
    print(f"replayed {sum(counts.values())} inputs ({counts}): {len(found)} problems")
    return 1 if found else 0


if __name__ == "__main__":
    sys.exit(main())

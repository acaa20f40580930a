"""Run every ``bench/bench_*.py`` module's ``main()`` in turn and print what each returns.

A benchmark module defines ``main() -> str | None``: the text it returns (usually a table) is
printed under a heading with the module's name. ``python -m bench NAME ...`` runs only the
modules whose name contains one of the given words.
"""

from __future__ import annotations

import importlib
import pkgutil
import sys
import time
from pathlib import Path


def discover() -> list[str]:
    """Names of the benchmark modules (``bench.bench_*``), sorted."""
    here = str(Path(__file__).resolve().parent)
    return sorted(
        f"bench.{m.name}" for m in pkgutil.iter_modules([here]) if m.name.startswith("bench_")
    )


def main(argv: list[str] | None = None) -> int:
    words = sys.argv[1:] if argv is None else argv
    names = [n for n in discover() if not words or any(w in n for w in words)]
    if not names:
        print(f"no benchmark matches {' '.join(words)!r}; found: {', '.join(discover())}")
        return 2
    for name in names:
        print(f"== {name} ==", flush=True)
        t0 = time.perf_counter()
        output = importlib.import_module(name).main()
        if output:
            print(output)
        print(f"({time.perf_counter() - t0:.1f} s)\n", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Run every benchmark of the project and print one table.

Usage::

    python -m benchmarks [--quick] [--json] [--only NAME ...]

Each ``benchmarks/bench_<area>.py`` exposes ``run(quick: bool = False) -> list[dict]``; each
row has at least ``benchmark``, ``metric``, ``ours``, and where they apply ``anchor`` (the
figure of the comparison method measured in the same run), ``target`` and ``pass``.
"""

from __future__ import annotations

import argparse
import importlib
import json
import platform
import sys
import time
import traceback
from pathlib import Path

HERE = Path(__file__).resolve().parent
ORDER = [
    "synth",
    "calib",
    "track",
    "extract",
    "camera-motion",
    "estimate",
    "controller",
    "live",
    "latency",
    "loop",
]


def discover() -> list[str]:
    """Benchmark areas: ``bench_<area>.py`` (underscores in the file name read as dashes)."""
    names = sorted(p.stem[len("bench_") :].replace("_", "-") for p in HERE.glob("bench_*.py"))
    return sorted(names, key=lambda n: (ORDER.index(n) if n in ORDER else len(ORDER), n))


def machine() -> str:
    import os

    return f"{platform.machine()} {os.cpu_count()} cores, Python {platform.python_version()}"


def fmt(v: object) -> str:
    if isinstance(v, bool):
        return "yes" if v else "NO"
    if isinstance(v, float):
        if v != v:
            return "-"
        a = abs(v)
        if a == 0 or 1e-3 <= a < 1e5:
            return f"{v:.4g}"
        return f"{v:.3e}"
    return "-" if v is None else str(v)


def print_table(rows: list[dict]) -> None:
    cols = ["benchmark", "metric", "ours", "anchor", "target", "pass"]
    cells = [[fmt(r.get(c)) for c in cols] for r in rows]
    widths = [
        max(len(c), *(len(x[i]) for x in cells)) if cells else len(c) for i, c in enumerate(cols)
    ]
    line = "  ".join(c.ljust(w) for c, w in zip(cols, widths, strict=True))
    print(line)
    print("  ".join("-" * w for w in widths))
    for x in cells:
        print("  ".join(v.ljust(w) for v, w in zip(x, widths, strict=True)))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="smaller cases (minutes, not tens)")
    ap.add_argument("--json", action="store_true", help="print the rows as JSON instead")
    ap.add_argument(
        "--only", nargs="*", default=None, help=f"areas to run ({', '.join(discover())})"
    )
    args = ap.parse_args(argv)
    sys.path.insert(0, str(HERE.parent))
    rows: list[dict] = []
    failed = []
    for name in discover():
        if args.only and name not in args.only:
            continue
        t0 = time.perf_counter()
        try:
            mod = importlib.import_module(f"benchmarks.bench_{name.replace('-', '_')}")
            got = mod.run(quick=args.quick)
        except Exception as exc:  # a broken benchmark is reported, the others still run
            traceback.print_exc(file=sys.stderr)
            failed.append(name)
            got = [{"benchmark": name, "metric": "error", "ours": f"{type(exc).__name__}: {exc}"}]
        for r in got:
            r.setdefault("benchmark", name)
        rows.extend(got)
        print(f"[{name}: {time.perf_counter() - t0:.1f} s]", file=sys.stderr)
    if args.json:
        print(json.dumps({"machine": machine(), "rows": rows}, indent=1, default=str))
    else:
        print(f"machine: {machine()}")
        print_table(rows)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())

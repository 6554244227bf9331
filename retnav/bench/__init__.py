"""`retnav-bench NAME`: the performance suite.

Each benchmark lives in ``retnav.bench.<name>`` and exposes ``run(small: bool = False) ->
list[dict]``; every dict is printed as one JSON line with a ``benchmark`` key and figures in
self-explaining keys with units. Benchmarks print figures; they never fail for being slow,
but the command exits non-zero when a benchmark cannot run at all.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
import traceback

BENCHMARKS = (
    "render",
    "collect",
    "dataset",
    "train",
    "infer",
    "geometry",
    "control",
    "navigate",
    "safety",
)


def run_benchmark(name: str, small: bool = False) -> list[dict]:
    """Run one benchmark by name and return its result rows (not printed)."""
    if name not in BENCHMARKS:
        raise SystemExit(f"unknown benchmark {name!r}; valid: {', '.join(BENCHMARKS)} or all")
    module = importlib.import_module(f"retnav.bench.{name}")
    rows = module.run(small=small)
    for row in rows:
        row.setdefault("benchmark", name)
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="retnav-bench", description=__doc__.splitlines()[0])
    parser.add_argument("name", help=f"one of {', '.join(BENCHMARKS)}, or all")
    parser.add_argument("--small", action="store_true", help="tiny sizes (used by the tests)")
    args = parser.parse_args(argv)
    names = BENCHMARKS if args.name == "all" else (args.name,)
    if args.name != "all" and args.name not in BENCHMARKS:
        parser.error(f"unknown benchmark {args.name!r}; valid: {', '.join(BENCHMARKS)}, all")
    failed = []
    for name in names:
        try:
            rows = run_benchmark(name, small=args.small)
        except ModuleNotFoundError as exc:
            if exc.name == f"retnav.bench.{name}":
                print(json.dumps({"benchmark": name, "error": "not implemented yet"}))
            else:
                traceback.print_exc()
                print(json.dumps({"benchmark": name, "error": repr(exc)}))
            failed.append(name)
            continue
        except Exception as exc:  # a benchmark that cannot run is reported, then exit != 0
            traceback.print_exc()
            print(json.dumps({"benchmark": name, "error": repr(exc)}))
            failed.append(name)
            continue
        for row in rows:
            print(json.dumps(row), flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())

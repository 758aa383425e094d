"""Regenerate the golden cases: ``python -m conformance.generate`` (from the project root).

Runs the reference on every input of `conformance.cases.golden_inputs` (fixed seed) and writes one
``conformance/cases/<function>.npz`` per function. ``--check`` regenerates in memory and compares
with the stored files instead, exiting non-zero if the reference or the inputs have drifted from
them (run it after changing the reference: a changed golden output is a change of the contract and
belongs in PROTOCOL.md). ``--only FUNCTION`` (repeatable) builds, checks or writes only that function's
cases, and writes no weights: a change of one function rewrites one file, whatever the last bits of
the others do on this machine's BLAS.
"""
from __future__ import annotations

import argparse
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

import reference

from .cases import golden_inputs, model_weights
from .store import CASES_DIR, Case, load, load_weights, save, save_weights


def build(weights: dict, only: set[str] | None = None) -> dict[str, list[Case]]:
    """function -> its golden cases with the reference's outputs (of the functions in `only`, if given)."""
    by_fn: dict[str, list[Case]] = defaultdict(list)
    for fn, name, kwargs, meta in golden_inputs(weights):
        if only is not None and fn not in only:
            continue
        output = getattr(reference, fn)(**kwargs)
        by_fn[fn].append(Case(fn, name, kwargs, output, meta))
    return by_fn


def _same(a, b) -> bool:
    if a is None or b is None or not isinstance(a, (tuple, dict, np.ndarray, float, int, str, bool, np.generic)):
        return a == b                                   # None, a FlowNet3DConfig
    if isinstance(a, tuple):
        return isinstance(b, tuple) and len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    a, b = np.asarray(a), np.asarray(b)
    return a.shape == b.shape and a.dtype.kind == b.dtype.kind and np.array_equal(a, b, equal_nan=a.dtype.kind == "f")


def check(by_fn: dict[str, list[Case]], directory: Path, only: set[str] | None = None) -> list[str]:
    """Differences between freshly built cases and the stored ones, as readable lines."""
    problems = []
    stored_files = {p.stem for p in directory.glob("*.npz") if only is None or p.stem in only}
    for fn in sorted(set(by_fn) | stored_files):
        if fn not in stored_files:
            problems.append(f"{fn}: no stored cases ({directory / (fn + '.npz')} is missing)")
            continue
        if fn not in by_fn:
            problems.append(f"{fn}: stored cases but no golden inputs in conformance/cases.py")
            continue
        stored = {c.name: c for c in load(directory / f"{fn}.npz")}
        fresh = {c.name: c for c in by_fn[fn]}
        for name in sorted(set(stored) ^ set(fresh)):
            problems.append(f"{fn}({name}): only {'stored' if name in stored else 'in cases.py'}")
        for name in sorted(set(stored) & set(fresh)):
            s, f = stored[name], fresh[name]
            if s.kwargs.keys() != f.kwargs.keys() or not all(_same(s.kwargs[k], f.kwargs[k]) for k in s.kwargs):
                problems.append(f"{fn}({name}): the stored inputs differ from cases.py")
            elif not _same(s.output, f.output):
                problems.append(f"{fn}({name}): the reference's output differs from the stored one")
    return problems


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m conformance.generate", description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="compare with the stored cases instead of writing them")
    parser.add_argument("--out", type=Path, default=CASES_DIR, help="directory of the case files (default: %(default)s)")
    parser.add_argument("--only", action="append", metavar="FUNCTION",
                        help="only this function's cases, and no weights (repeatable)")
    args = parser.parse_args(argv)
    only = set(args.only) if args.only else None
    weights = model_weights()
    by_fn = build(weights, only)
    if only is not None and only - set(by_fn):
        parser.error(f"no golden cases of {', '.join(sorted(only - set(by_fn)))}")
    if args.check:
        problems = [f"weights {name}: the stored weights differ from cases.py"
                    for name, (params, config) in weights.items()
                    if only is None and (not (args.out / "weights" / f"{name}.npz").exists()
                                         or not _same((params, config), load_weights(name, args.out)))]
        problems += check(by_fn, args.out, only)
        for line in problems:
            print(line)
        n = sum(len(v) for v in by_fn.values())
        print(f"{n} golden cases of {len(by_fn)} functions: "
              + ("up to date" if not problems else f"{len(problems)} difference(s)"))
        return 1 if problems else 0
    total = 0
    for name, (params, config) in weights.items() if only is None else ():
        path = save_weights(name, params, config, args.out)
        total += path.stat().st_size
        print(f"{path}: FlowNet3D weights ({config.features} variant)")
    for fn, cases in sorted(by_fn.items()):
        path = save(fn, cases, args.out)
        total += path.stat().st_size
        print(f"{path}: {len(cases)} cases")
    print(f"{sum(len(v) for v in by_fn.values())} cases, {total / 1024:.0f} KiB")
    return 0


if __name__ == "__main__":
    sys.exit(main())

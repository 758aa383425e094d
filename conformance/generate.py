"""Regenerate the golden cases: ``python -m conformance.generate`` (from the project root).

Runs the reference on every input of `golden_inputs` (the makers of `conformance.cases` and
`conformance.cases_recon`, fixed seed) and writes one
``conformance/cases/<function>.npz`` per function. ``--check`` regenerates in memory and compares
with the stored files instead, exiting non-zero if the reference or the inputs have drifted from
them (run it after changing the reference: a changed golden output is a change of the contract and
belongs in PROTOCOL.md). ``--only FUNCTION`` (repeatable) builds, checks or writes only that function's
cases, and writes no weights: a change of one function rewrites one file, whatever the last bits of
the others do on this machine's BLAS; in that file, the cases whose stored inputs and output agree
with the fresh ones up to platform rounding keep their stored values (`keep_stored`).
``--only tables`` (re)writes or checks ``cases/tables.json`` (`conformance.config_tables`), which a full run
writes too.
"""
from __future__ import annotations

import argparse
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

import reference

from .cases import (
    GRADIENTS, ball_cases, fps_cases, interpolate_cases, knn_cases, loss_cases, metrics_cases, model_cases,
    model_weights, normals_cases,
)
from .cases_recon import recon_inputs
from .compare import PERTURB, stable_elements
from .store import CASES_DIR, Case, load, load_weights, save, save_weights
from .config_tables import TABLES_FILE, differences, load_tables, save_tables, tables
from .tolerances import tolerance


def golden_inputs(weights: dict | None = None) -> list[tuple[str, str, dict, dict]]:
    """Every golden case as (function, case name, keyword arguments, meta); `weights` are the model's
    weight sets (`model_weights()` unless given): the makers of `cases`, then the reconstruction's of
    `cases_recon`."""
    out = []
    for fn, make in (("farthest_point_sample", fps_cases), ("ball_query", ball_cases), ("knn", knn_cases),
                     ("interpolate_three_nn", interpolate_cases), ("estimate_normals", normals_cases)):
        out += [(fn, name, kw, {}) for name, kw in make()]
    for fn, name, kw in loss_cases():
        out.append((fn, name, kw, {}))
        out.append((GRADIENTS[fn], name, kw, {}))
    out += [(fn, name, kw, {}) for fn, name, kw in metrics_cases()]
    out += model_cases(weights if weights is not None else model_weights())
    out += [(fn, name, kw, {}) for fn, name, kw in recon_inputs()]
    return out


def build(weights: dict, only: set[str] | None = None) -> dict[str, list[Case]]:
    """function -> its golden cases with the reference's outputs (of the functions in `only`, if given).
    The functions that round to pixels or voxels (`compare.PERTURB`) also store ``meta/stable``, the
    elements their input determines, so that the golden comparison does not depend on the reference
    under test."""
    by_fn: dict[str, list[Case]] = defaultdict(list)
    for fn, name, kwargs, meta in golden_inputs(weights):
        if only is not None and fn not in only:
            continue
        output = getattr(reference, fn)(**kwargs)
        if fn in PERTURB:
            meta = {**meta, "stable": stable_elements(fn, kwargs, output, tolerance(fn))}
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


def _close(a, b) -> bool:
    """`_same` up to platform rounding (BLAS and libm differ by ~1e-15 relative between machines)."""
    if isinstance(a, (tuple, list)) and isinstance(b, (tuple, list)):
        return len(a) == len(b) and all(_close(x, y) for x, y in zip(a, b))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_close(a[k], b[k]) for k in a)
    if isinstance(a, (np.ndarray, float, np.floating)) and isinstance(b, (np.ndarray, float, np.floating)):
        a, b = np.asarray(a), np.asarray(b)
        if a.dtype.kind == "f" and b.dtype.kind == "f":
            return a.shape == b.shape and bool(np.allclose(a, b, rtol=1e-12, atol=1e-15, equal_nan=True))
    return _same(a, b)


def keep_stored(fn: str, fresh: list[Case], directory: Path) -> list[Case]:
    """`fresh`, except that a case whose stored inputs and output agree with the fresh ones up to
    platform rounding keeps its stored values (so regenerating on another machine rewrites what
    changed, not the last bits of everything)."""
    path = directory / f"{fn}.npz"
    stored = {c.name: c for c in load(path)} if path.exists() else {}
    out = []
    for c in fresh:
        s = stored.get(c.name)
        if s is not None and s.kwargs.keys() == c.kwargs.keys() and all(
                _close(s.kwargs[k], c.kwargs[k]) for k in c.kwargs) and _close(s.output, c.output):
            meta = dict(c.meta)
            if "stable" in meta:
                meta["stable"] = stable_elements(fn, s.kwargs, s.output, tolerance(fn))
            c = Case(fn, c.name, s.kwargs, s.output, meta)
        out.append(c)
    return out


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
            elif ("stable" in s.meta) != ("stable" in f.meta) or (
                    "stable" in f.meta and not _same(s.meta["stable"], f.meta["stable"])):
                problems.append(f"{fn}({name}): the stored mask of stable elements differs")
    return problems


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m conformance.generate", description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="compare with the stored cases instead of writing them")
    parser.add_argument("--out", type=Path, default=CASES_DIR, help="directory of the case files (default: %(default)s)")
    parser.add_argument("--only", action="append", metavar="FUNCTION",
                        help="only this function's cases, and no weights (repeatable)")
    args = parser.parse_args(argv)
    only = set(args.only) if args.only else None
    with_tables = only is None or "tables" in only
    if only is not None:
        only.discard("tables")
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
        if with_tables:
            problems += ([f"tables: {line}" for line in differences(tables(), load_tables(args.out))]
                         if (args.out / TABLES_FILE).exists() else [f"tables: {args.out / TABLES_FILE} is missing"])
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
    if with_tables:
        path = save_tables(args.out)
        total += path.stat().st_size
        print(f"{path}: the FlowNet3D and pipeline tables")
    for fn, cases in sorted(by_fn.items()):
        if only is not None:
            cases = keep_stored(fn, cases, args.out)
        path = save(fn, cases, args.out)
        total += path.stat().st_size
        print(f"{path}: {len(cases)} cases")
    print(f"{sum(len(v) for v in by_fn.values())} cases, {total / 1024:.0f} KiB")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Summarise the mutation sessions: ``python -m conformance.mutation.report [mutants]``.

Reads every ``mutants/**/w*/<module>.sqlite`` and prints, per module and in total: the mutants
cosmic-ray generated, those `restrict` skipped, those run, killed (timeouts counted apart),
survived and incompetent; then each survivor (module:line, operator, the mutated line, what `select`
ran), as Markdown for ``conformance/results/mutation.md``. ``--equivalent FILE`` names survivors
judged equivalent (lines ``module.py:LINE:COL OPERATOR  reason``), to compute the share killed of the
non-equivalent mutants.
"""
from __future__ import annotations

import argparse
import sqlite3
import sys
from collections import Counter
from pathlib import Path


def rows(db: Path):
    con = sqlite3.connect(db)
    q = ("select m.module_path, m.operator_name, m.start_pos_row, m.start_pos_col, r.worker_outcome, r.test_outcome, "
         "r.output, r.diff, m.occurrence from mutation_specs m left join work_results r on r.job_id = m.job_id")
    yield from con.execute(q)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dir", nargs="?", type=Path, default=Path("mutants"))
    parser.add_argument("--equivalent", type=Path, help="survivors judged equivalent, one 'file:line:col OPERATOR reason' a line")
    args = parser.parse_args(argv)
    equivalent = {}
    if args.equivalent and args.equivalent.exists():
        for line in args.equivalent.read_text().splitlines():
            if line.strip() and not line.startswith("#"):
                key, op, *why = line.split(None, 2)
                equivalent[(key, op)] = why[0] if why else ""
    per: dict[str, Counter] = {}
    survivors = []
    seconds = 0
    seen: set = set()
    for db in sorted(args.dir.glob("**/w*/*.sqlite")):
        sec = db.with_suffix(".seconds")
        seconds += int(sec.read_text()) if sec.exists() else 0
        for path, op, line, col, worker, test, output, diff, occurrence in rows(db):
            worker, test = (worker or "").lower() or None, (test or "").lower()
            name = Path(path).name
            if worker == "skipped" and (output or "").startswith("shard:"):
                continue                       # run in the other shard's session (run.py --shards)
            if (name, op, occurrence) in seen:
                continue                       # a mutant skipped alike in every shard's session
            seen.add((name, op, occurrence))
            c = per.setdefault(name, Counter())
            c["generated"] += 1
            if worker == "skipped":
                c["skipped"] += 1
                continue
            if worker is None:
                c["pending"] += 1
                continue
            c["run"] += 1
            if test == "killed":
                c["timeout" if (output or "").strip() == "timeout" else "killed"] += 1
            elif test == "survived":
                key = (f"{name}:{line}:{col}", op.replace("core/", ""))
                if key in equivalent:
                    c["equivalent"] += 1
                else:
                    c["survived"] += 1
                src = Path(path).read_text().splitlines()[line - 1].strip() if Path(path).exists() else ""
                added = [d[1:].strip() for d in (diff or "").splitlines() if d.startswith("+") and not d.startswith("+++")]
                sel = next((s for s in (output or "").splitlines() if s.startswith("select:")), "")
                survivors.append((key, src, added[0] if added else "", sel, equivalent.get(key)))
            else:
                c["incompetent"] += 1
    cols = ["generated", "skipped", "run", "killed", "timeout", "survived", "equivalent", "incompetent", "pending"]
    total = Counter()
    print("| module | " + " | ".join(cols) + " | killed of non-equivalent |")
    print("| --- " * (len(cols) + 2) + "|")
    for name, c in sorted(per.items()):
        total.update(c)
        print(_row(name, c, cols))
    print(_row("**total**", total, cols))
    print(f"\nsession time (sum of the modules' init + restrict + exec): {seconds} s")
    print("\n| mutant | operator | line | mutated to | select | equivalent |\n| --- | --- | --- | --- | --- | --- |")
    for (key, op), src, new, sel, eq in survivors:
        cell = lambda text: text.replace("|", "\\|")  # noqa: E731 (a pipe in code would split the table's cell)
        print(f"| `{key}` | {op} | `{cell(src)}` | `{cell(new)}` | {sel.removeprefix('select: ')} | {cell(eq or '')} |")
    return 0


def _row(name, c, cols) -> str:
    non_eq = c["killed"] + c["timeout"] + c["survived"]
    share = f"{100 * (c['killed'] + c['timeout']) / non_eq:.1f} %" if non_eq else "-"
    return f"| {name} | " + " | ".join(str(c[k]) for k in cols) + f" | {share} |"


if __name__ == "__main__":
    sys.exit(main())

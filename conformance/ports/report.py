"""Build `conformance/results/ports.md`: every adapter of `conformance.ports` through `pytest conformance/`.

    python -m conformance.ports.report                  # all adapters, writes conformance/results/ports.md
    python -m conformance.ports.report --only scipy_port,numpy_port --output /tmp/ports.md

Each adapter runs in its own subprocess, ``python -m pytest conformance -p conformance.ports.collect``
with ``CONFORMANCE_PORT=conformance.ports.<adapter>`` and the CI profile (derandomised, 4 live examples
per function), two at a time. The table gives, per library and function, the golden and live cases
passed and failed (``-`` where the library offers no such function), and for each failing function
the suite's own first message with its cause from `conformance.ports.causes`; bad input (the
protocol's ``ValueError`` naming the argument) is tallied apart. A library whose distribution is not
installed, or whose adapter does not import, is listed as such.

Exit status 0 once the table is written; 1 if a failure has no stated cause (the table says so too).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

from conformance.spec import FUNCTIONS

from . import PORTS
from .causes import BAD_INPUT, CAUSES
from .collect import COLLECT_ENV

ROOT = Path(__file__).resolve().parents[2]
OUTPUT = ROOT / "conformance" / "results" / "ports.md"
COMMAND = "python -m conformance.ports.report"
NO_CAUSE = "**cause not stated**"
MAX_CRASHES = 5            # tests that kill the interpreter, deselected one by one before giving up


@dataclass
class Outcome:
    module: str
    library: str
    dist: str
    status: str = "ran"                        # ran | not installed | does not import | crashed
    detail: str = ""
    version: str = ""
    records: list = field(default_factory=list)
    seconds: float = 0.0

    def tally(self, fn: str, kinds=("golden", "live")) -> dict[str, int]:
        out = {"pass": 0, "fail": 0, "missing": 0, "skip": 0}
        for r in self.records:
            if r["function"] == fn and r["kind"] in kinds:
                out[r["outcome"]] += 1
        return out

    def offered(self) -> list[str]:
        return [fn for fn in FUNCTIONS if any(r["function"] == fn and r["outcome"] != "missing" for r in self.records)]

    def failures(self, fn: str, limit: int = 6) -> list[str]:
        """The messages of the failing golden cases, then of the first failing live case."""
        golden = [r["message"] for r in self.records if r["function"] == fn and r["kind"] == "golden"
                  and r["outcome"] == "fail"]
        live = [r["message"] for r in self.records if r["function"] == fn and r["kind"] == "live"
                and r["outcome"] == "fail"]
        return golden[:limit] + live[:1]

    def crashes(self) -> list[str]:
        return [r["message"] for r in self.records if "killed the Python interpreter" in r["message"]]

    def first_failure(self, fn: str, kinds=("golden", "live")) -> str:
        for kind in kinds:                     # the golden cases first: they name the edge case
            for r in self.records:
                if r["function"] == fn and r["kind"] == kind and r["outcome"] == "fail":
                    return r["message"]
        return ""


def run(module: str) -> Outcome:
    library, dist = PORTS[module]
    out = Outcome(module, library, dist)
    try:
        version(dist)
    except PackageNotFoundError:
        out.status, out.detail = "not installed", f"the distribution {dist!r} is not installed (pip install -e \".[ports]\")"
        return out
    env = {k: v for k, v in os.environ.items() if not k.startswith("CONFORMANCE_")}
    env.update(CONFORMANCE_PORT=f"conformance.ports.{module}", HYPOTHESIS_PROFILE="ci", OMP_NUM_THREADS="1",
               PYTHONHASHSEED="0")
    cmd = [sys.executable, "-m", "pytest", "conformance", "-q", "-p", "no:cacheprovider", "-p",
           "conformance.ports.collect", "-o", "addopts="]
    records: dict[str, dict] = {}
    crashed: list[str] = []
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        for attempt in range(MAX_CRASHES + 1):
            path = Path(tmp) / f"records{attempt}.jsonl"
            env[COLLECT_ENV] = str(path)
            deselect = [arg for nodeid in crashed for arg in ("--deselect", nodeid)]
            proc = subprocess.run(cmd + deselect, cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
            if not path.exists():              # the port did not import: the suite stops before any test
                lines = [line for line in (proc.stderr + proc.stdout).splitlines() if line.strip()]
                detail = next((line for line in lines if "could not be imported" in line), lines[-1] if lines else "")
                out.status = "does not import" if "could not be imported" in detail else "crashed"
                out.detail = detail.strip().removeprefix("ERROR: ")
                return out
            header, *lines = [json.loads(line) for line in path.read_text().splitlines()]
            out.version = header["version"]
            records.update({r["nodeid"]: r for r in lines})
            running = Path(str(path) + ".running")
            if proc.returncode >= 0 or not running.exists():
                break
            nodeid = running.read_text()          # killed by a signal inside this test: record it, go on without it
            crashed.append(nodeid)
            records[nodeid] = {"nodeid": nodeid, "function": _function_of(nodeid), "kind": _kind_of(nodeid),
                               "outcome": "fail", "message": f"{_function_of(nodeid)}({_case_of(nodeid)}): killed the "
                               f"Python interpreter ({_signal_name(-proc.returncode)})"}
    out.seconds = time.perf_counter() - start
    out.records = list(records.values())
    return out


def _param(nodeid: str) -> str:
    return nodeid.split("[", 1)[1].rstrip("]") if "[" in nodeid else ""


def _function_of(nodeid: str) -> str:
    return _param(nodeid).split("-", 1)[0]


def _case_of(nodeid: str) -> str:
    parts = _param(nodeid).split("-", 1)
    return parts[1] if len(parts) > 1 else "live"


def _kind_of(nodeid: str) -> str:
    module = nodeid.split("::")[0].rsplit("/", 1)[-1]
    return {"test_golden.py": "golden", "test_live.py": "live", "test_bad_input.py": "bad_input"}.get(module, module)


def _signal_name(number: int) -> str:
    import signal

    try:
        return f"{signal.Signals(number).name}, signal {number}"
    except ValueError:
        return f"signal {number}"


def _cell(t: dict[str, int]) -> str:
    total = t["pass"] + t["fail"]
    if total == 0:
        return "-"
    return f"pass {t['pass']}" if t["fail"] == 0 else f"**FAIL** {t['fail']}/{total}"


def _code(text: str, limit: int = 700) -> str:
    text = " ".join(text.split())
    if len(text) > limit:
        text = text[: limit - 3] + "..."
    return "`" + text.replace("`", "'").replace("|", "\\|") + "`"


def render(outcomes: list[Outcome]) -> tuple[str, list[str]]:
    ran = [o for o in outcomes if o.status == "ran"]
    fns = [fn for fn in FUNCTIONS if any(fn in o.offered() for o in ran)]
    unstated: list[str] = []
    lines = [
        "# Real libraries through `pytest conformance/`",
        "",
        f"Generated by `{COMMAND}` (do not edit by hand: the causes live in `conformance/ports/causes.py`, "
        "the adapters in `conformance/ports/`). Each library runs the whole suite through its adapter, which "
        "translates conventions only (argument order, units, index bases, origins, output layout; each stated "
        "in the adapter's docstring) and never results. CI profile: the golden cases, 4 derandomised live "
        "examples per function (fewer for the expensive ones), and the bad-input cases.",
        "",
        "## Libraries",
        "",
        "| library | adapter | version | functions offered | pass | fail | golden + live cases passed | "
        "bad input rejected |",
        "| --- | --- | --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for o in outcomes:
        if o.status != "ran":
            lines.append(f"| {o.library} | `conformance.ports.{o.module}` | {o.status}: {o.detail} | | | | | |")
            continue
        offered = o.offered()
        failing = [fn for fn in offered if o.tally(fn)["fail"]]
        res = [o.tally(fn) for fn in offered]
        bad = [o.tally(fn, ("bad_input",)) for fn in offered]
        passed, total = sum(t["pass"] for t in res), sum(t["pass"] + t["fail"] for t in res)
        bpass, btotal = sum(t["pass"] for t in bad), sum(t["pass"] + t["fail"] for t in bad)
        lines.append(f"| {o.library} | `conformance.ports.{o.module}` | {o.version} | {len(offered)} | "
                     f"{len(offered) - len(failing)} | {len(failing)} | {passed}/{total} | {bpass}/{btotal} |")
    lines += ["", "## Results: golden and live cases", "",
              "`pass n`: all n cases agree with the reference; `FAIL f/n`: f of n cases fail (the first "
              "message and the cause are below); `-`: the library offers no such function (missing).", ""]
    lines.append("| function | " + " | ".join(o.library for o in ran) + " |")
    lines.append("| --- | " + " | ".join("---" for _ in ran) + " |")
    for fn in fns:
        lines.append(f"| `{fn}` | " + " | ".join(_cell(o.tally(fn)) for o in ran) + " |")
    others = [fn for fn in FUNCTIONS if fn not in fns]
    lines += ["", "No adapter here offers " + ", ".join(f"`{fn}`" for fn in others)
              + " (see each adapter's docstring for what its library lacks)." if others else ""]
    lines += ["", "## Failures and their causes", ""]
    any_failure = False
    for o in ran:
        for fn in o.offered():
            if not o.tally(fn)["fail"]:
                continue
            any_failure = True
            cause = CAUSES.get((o.module, fn))
            if cause is None:
                unstated.append(f"{o.module}.{fn}")
            lines += [f"### {o.library}: `{fn}`", "", "The suite's messages (each failing golden case, then the first "
                      "failing live case):", ""]
            lines += [f"- {_code(msg)}" for msg in o.failures(fn)]
            lines += ["", f"Cause ({cause.kind}): {cause.text}" if cause else f"Cause: {NO_CAUSE}", ""]
    if not any_failure:
        lines += ["None.", ""]
    lines += ["## Bad input", "",
              "The protocol's contract that bad input raises `ValueError` naming the argument (PROTOCOL.md, "
              "\"Bad input\") is this project's, not the libraries'; adapters add no validation, so this "
              "tallies what each library checks by itself.", "",
              "| library | rejected as the protocol asks | first failure | killed the interpreter | cause |",
              "| --- | ---: | --- | --- | --- |"]
    for o in ran:
        bad = {fn: o.tally(fn, ("bad_input",)) for fn in o.offered()}
        bpass, btotal = sum(t["pass"] for t in bad.values()), sum(t["pass"] + t["fail"] for t in bad.values())
        first = next((o.first_failure(fn, ("bad_input",)) for fn in o.offered() if bad[fn]["fail"]), "")
        cause = BAD_INPUT.get(o.module)
        if first and cause is None:
            unstated.append(f"{o.module} (bad input)")
        crashes = "; ".join(_code(c, 200) for c in o.crashes()) or "no"
        lines.append(f"| {o.library} | {bpass}/{btotal} | {_code(first, 200) if first else 'none'} | {crashes} | "
                     f"{cause if cause else (NO_CAUSE if first else '')} |")
    lines.append("")
    return "\n".join(lines), unstated


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--only", help="comma-separated adapter modules (default: all of conformance.ports.PORTS)")
    parser.add_argument("--output", type=Path, default=OUTPUT)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--records", type=Path, help="also write every test's outcome and message here (JSON)")
    parser.add_argument("--from-records", type=Path, help="render the table from a --records file instead of "
                        "running the suite (after editing causes.py)")
    args = parser.parse_args(argv)
    modules = args.only.split(",") if args.only else list(PORTS)
    unknown = [m for m in modules if m not in PORTS]
    if unknown:
        parser.error(f"unknown adapters {unknown}; known: {sorted(PORTS)}")
    if args.from_records:
        saved = json.loads(args.from_records.read_text())
        outcomes = [Outcome(m, *PORTS[m], **saved[m]) for m in modules]
    else:
        with ThreadPoolExecutor(max_workers=args.jobs) as pool:
            outcomes = list(pool.map(run, modules))
    for o in outcomes:
        print(f"{o.module:<16} {o.status:<16} {o.seconds:6.1f} s  {o.version or o.detail}", file=sys.stderr)
    import resource

    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    print(f"{children.ru_utime + children.ru_stime:.0f} s of CPU in the suite's runs", file=sys.stderr)
    if args.records:
        args.records.write_text(json.dumps({o.module: {"status": o.status, "detail": o.detail, "version": o.version,
                                                       "records": o.records} for o in outcomes}, indent=1))
    text, unstated = render(outcomes)
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(text)
    print(f"wrote {args.output}", file=sys.stderr)
    if unstated:
        print("failures without a stated cause (add them to conformance/ports/causes.py): " + ", ".join(unstated),
              file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())

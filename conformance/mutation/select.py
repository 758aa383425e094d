"""cosmic-ray's test command: run the golden and bad-input tests that execute the mutated code.

``python -m conformance.mutation.select`` in the run directory (a copy of the project, see
``run.sh``). It finds the mutated line by comparing ``reference/`` with the unmutated copy in
``.pristine/reference/``, the innermost function around it, and from ``.trace.json`` (`trace`) the
tests that call that function; then runs them with the reference as the port
(``CONFORMANCE_PORT=reference``: the mutant against the stored golden outputs), stopping at the first
failure. A mutated line outside every function (a module constant, a table's default) runs all the
golden and bad-input tests. Exit status 0: the mutant survived; non-zero: killed.
"""
from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
from pathlib import Path

SUITE = ["conformance/test_config_tables.py", "conformance/test_golden.py", "conformance/test_bad_input.py"]
#: a module-level line (a constant, a table's default): the tables first, on their own (they load no
#: golden case), then everything
MODULE_LEVEL = ["conformance/test_config_tables.py", "--then", *SUITE]


def mutated_line(root: Path) -> tuple[str, int] | None:
    for path in sorted((root / "reference").glob("*.py")):
        pristine = root / ".pristine" / "reference" / path.name
        new, old = path.read_text().splitlines(), pristine.read_text().splitlines()
        if new != old:
            return path.name, next(i for i, (a, b) in enumerate(zip(new, old), 1) if a != b)
    return None


def enclosing_functions(source: str, line: int) -> list[tuple[int, str]]:
    """First lines (as `co_firstlineno`: the first decorator's) and names of the functions around
    `line`, innermost first."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
            first = min([node.lineno] + [d.lineno for d in getattr(node, "decorator_list", [])])
            if first <= line <= node.end_lineno:
                found.append((node.end_lineno - first, first, getattr(node, "name", "<lambda>")))
    return [(first, name) for _, first, name in sorted(found)]


def _order(tests: list[str], name: str) -> list[str]:
    """The golden cases of the mutated function first (they kill most mutants), then the others,
    then the bad-input tests: ``-x`` stops at the first failure."""
    def rank(t):
        return (0 if f"test_golden[{name}-" in t else 1 if "test_golden" in t else 2, t)
    return sorted(tests, key=rank)


def tests_for(root: Path) -> tuple[str, list[str]]:
    where = mutated_line(root)
    if where is None:
        return "no mutated line found", SUITE
    name, line = where
    trace = json.loads((root / ".trace.json").read_text())
    source = (root / ".pristine" / "reference" / name).read_text()
    functions = enclosing_functions(source, line)
    if not functions:
        return f"{name}:{line} is module level: the whole suite", MODULE_LEVEL
    outer = functions[-1][1]
    for first, _ in functions:
        tests = trace.get(f"{name}:{first}")
        if tests:
            return f"{name}:{line} in {outer} (the function at line {first}): {len(tests)} tests", _order(tests, outer)
    return f"{name}:{line}: no golden or bad-input test runs this function", []


def main() -> int:
    root = Path.cwd()
    why, tests = tests_for(root)
    print(f"select: {why}", flush=True)
    if not tests:
        return 0                                   # nothing executes the mutant: it survives
    golden = {t.split("[", 1)[1].split("-", 1)[0] for t in tests if "test_golden.py::test_golden[" in t}
    only = ",".join(sorted(golden)) if all("test_golden.py" not in t or "[" in t for t in tests) else ""
    env = dict(os.environ, CONFORMANCE_PORT="reference", CONFORMANCE_GOLDEN=only, OPENBLAS_NUM_THREADS="1",
               OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    pytest = [sys.executable, "-m", "pytest", "-x", "-q", "--no-header", "-p", "no:cacheprovider"]
    if "--then" in tests:
        first, rest = tests[:tests.index("--then")], tests[tests.index("--then") + 1:]
        status = subprocess.run([*pytest, *first], env=env).returncode
        if status != 0:
            return status
        tests = rest
    os.execve(sys.executable, [*pytest, *tests], env)
    return 2                                       # not reached


if __name__ == "__main__":
    sys.exit(main())

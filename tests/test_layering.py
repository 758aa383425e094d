"""The layering of the README, "Layout", checked in fresh interpreters.

`reference/` imports neither torch nor `fast`; the plain tables `fast` reads from it
(`reference.flownet3d_config`: `FlowNet3DConfig` and the weight-file format; `reference.pipeline_config`:
`PipelineConfig`) pull NumPy alone, so reading them loads none of the reference's SciPy, scikit-image or
trimesh code; and `fast` reads nothing else of `reference`. Each check is a subprocess: this test
process has long imported everything.
"""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
HEAVY = "{'scipy', 'skimage', 'trimesh', 'torch'}"


def _python(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize("module", ["reference.flownet3d_config", "reference.pipeline_config"])
def test_the_shared_tables_import_numpy_alone(module):
    proc = _python(f"import {module}, sys; loaded = {HEAVY} & set(sys.modules); assert not loaded, sorted(loaded)")
    assert proc.returncode == 0, f"import {module} pulled heavy modules:\n{proc.stderr}"


def test_the_reference_imports_neither_torch_nor_fast():
    proc = _python("import reference, sys; [getattr(reference, n) for n in reference.__all__]; "
                   "bad = sorted(m for m in sys.modules if m == 'torch' or m == 'fast' or m.startswith('fast.')); "
                   "assert not bad, bad")
    assert proc.returncode == 0, proc.stderr


def test_fast_reads_only_the_plain_tables_of_the_reference():
    allowed = "{'reference', 'reference._checks', 'reference.flownet3d_config', 'reference.pipeline_config'}"
    proc = _python("import fast, fast.pipeline, fast.inference, fast.evaluate, fast.train, fast.reconstruct, sys; "
                   f"extra = sorted(m for m in sys.modules if m.split('.')[0] == 'reference' and m not in {allowed}); "
                   "assert not extra, extra")
    assert proc.returncode == 0, f"fast imported more of reference than its tables:\n{proc.stderr}"


def test_the_lazy_package_still_exposes_every_name():
    import reference
    for name in reference.__all__:
        assert callable(getattr(reference, name)), name
    with pytest.raises(AttributeError, match="no_such_function"):
        reference.no_such_function  # noqa: B018


# --------------------------------------------------------------------------------------------------
# the import graph of fast/, drawn from the code (every import statement, at module level or inside a
# function, parsed with ast), and in fresh interpreters
# --------------------------------------------------------------------------------------------------
#: the command lines: `python -m fast.train`, `fast.evaluate`, `fast.reconstruct`, `fast.data` (folder check)
COMMAND_LINES = {"fast.train", "fast.evaluate", "fast.reconstruct", "fast.data.__main__"}
#: what code outside fast/ may take from a command line: its entry points, never its internals
ENTRY_POINTS = {"main", "train", "run", "build_parser"}
#: the one exception, and why
EXEMPT = {"benchmarks/_frame_run.py": "it also times the older checkout benchmarks/reconstruction_speed.py compares "
                                      "against, whose only model loader was fast.reconstruct's (its docstring)"}


def _modules(package: str) -> dict[str, tuple[Path, bool]]:
    """Dotted module name -> (file, is a package's __init__) for every .py under `package`."""
    out = {}
    for path in sorted((ROOT / package).rglob("*.py")):
        parts = list(path.relative_to(ROOT).with_suffix("").parts)
        is_package = parts[-1] == "__init__"
        out[".".join(parts[:-1] if is_package else parts)] = (path, is_package)
    return out


def _imports(name: str, path: Path, is_package: bool, known) -> dict[str, set[str]]:
    """Module -> the names used from it, for every import statement of the file (absolute or relative,
    at any depth): ``from m import a`` uses ``a``; a module bound to a name (``import m as M``, ``from p
    import m``) uses the attributes read from that name (``M.a``), or ``*`` if none is."""
    import ast

    base = name.split(".") if is_package else name.split(".")[:-1]
    tree = ast.parse(path.read_text())
    found: dict[str, set[str]] = {}
    bound: dict[str, str] = {}  # local name -> the module it is
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                found.setdefault(alias.name, set())
                if alias.asname:
                    bound[alias.asname] = alias.name
        elif isinstance(node, ast.ImportFrom):
            module = (".".join(base[:len(base) - node.level + 1] + ([node.module] if node.module else []))
                      if node.level else node.module)
            for alias in node.names:
                sub = f"{module}.{alias.name}"
                if sub in known:
                    found.setdefault(sub, set())
                    bound[alias.asname or alias.name] = sub
                else:
                    found.setdefault(module, set()).add(alias.name)
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in bound:
            found[bound[node.value.id]].add(node.attr)
    return {m: names or {"*"} for m, names in found.items()}


def _fast_graph() -> dict[str, set[str]]:
    mods = _modules("fast")
    return {n: {m for m in _imports(n, p, pkg, mods) if m in mods and m != n} for n, (p, pkg) in mods.items()}


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle of `graph` as a path, or None."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(n):
        state[n] = 1
        stack.append(n)
        for m in sorted(graph[n]):
            if state.get(m) == 1:
                return stack[stack.index(m):] + [m]
            if m not in state and (found := visit(m)):
                return found
        state[n] = 2
        stack.pop()
        return None

    for n in sorted(graph):
        if n not in state and (found := visit(n)):
            return found
    return None


def test_the_graph_sees_function_level_imports(tmp_path):
    """The parser finds an import inside a function (the kind that once hid a cycle) and names a cycle."""
    (tmp_path / "pkg").mkdir()
    (tmp_path / "pkg" / "__init__.py").write_text("")
    (tmp_path / "pkg" / "a.py").write_text("from .b import f\n")
    (tmp_path / "pkg" / "b.py").write_text("def f():\n    from . import a\n    from .a import g\n")
    known = {"pkg", "pkg.a", "pkg.b"}
    graph = {n: {m for m in _imports(n, tmp_path / (n.replace(".", "/") + ".py"), False, known) if m in known and m != n}
             for n in ("pkg.a", "pkg.b")}
    assert graph == {"pkg.a": {"pkg.b"}, "pkg.b": {"pkg.a"}}
    assert _cycle(graph) in (["pkg.a", "pkg.b", "pkg.a"], ["pkg.b", "pkg.a", "pkg.b"])
    assert _cycle({"x": {"y"}, "y": set()}) is None


def test_fast_has_no_import_cycle():
    cycle = _cycle(_fast_graph())
    assert cycle is None, "import cycle in fast/: " + " -> ".join(cycle)


def test_no_module_but_a_command_line_imports_a_command_line():
    arrows = sorted(f"{n} -> {m}" for n, targets in _fast_graph().items() if n not in COMMAND_LINES
                    for m in targets & COMMAND_LINES)
    assert not arrows, f"core modules import command lines: {arrows}"


def test_tutorials_and_benchmarks_take_only_entry_points_from_a_command_line():
    """A tutorial or a benchmark uses the library; from a command line only what a user runs
    (`main`, `train`, `run`, `build_parser`), never its internals."""
    known = _modules("fast")
    bad = []
    for folder in ("tutorials", "benchmarks"):
        for path in sorted((ROOT / folder).glob("*.py")):
            name = f"{folder}.{path.stem}"
            if str(path.relative_to(ROOT)) in EXEMPT:
                continue
            for module, names in _imports(name, path, False, known).items():
                if module in COMMAND_LINES and not names <= ENTRY_POINTS:
                    bad.append(f"{path.relative_to(ROOT)}: {module} {sorted(names - ENTRY_POINTS)}")
    assert not bad, bad


@pytest.mark.parametrize("module", ["fast", "fast.pipeline", "fast.inference", "fast.checkpoint", "fast.evaluation",
                                    "fast.figures", "fast.training.runs", "fast.training.log", "fast.training.batches"])
def test_importing_the_core_loads_no_command_line(module):
    cli = sorted(COMMAND_LINES)
    proc = _python(f"import {module}, sys; loaded = sorted(set({cli!r}) & set(sys.modules)); assert not loaded, loaded")
    assert proc.returncode == 0, f"import {module} loaded a command line:\n{proc.stderr}"


def test_train_is_a_short_script():
    """`fast/train.py` is the loop (parse, build, loop, save); what others reuse lives in library modules."""
    lines = (ROOT / "fast" / "train.py").read_text().splitlines()
    assert len(lines) <= 320, f"fast/train.py has {len(lines)} lines"

"""Keep the constants of the contract, skip every other mutant: a cosmic-ray work-db filter.

``python -m conformance.mutation.restrict SESSION.sqlite``. Issue 17 asks for each epsilon,
threshold, offset, clamp and default weight to be exercised; of all the mutants cosmic-ray makes it
keeps those, and marks the rest ``skipped`` (reason in the result's output):

kept
    - ``core/NumberReplacer``: every numeric literal (epsilons, thresholds, clamps, default
      arguments, weights, steps, module constants, the configuration tables' defaults), with one of
      cosmic-ray's two offsets, +1 or -1, picked by ``crc32("file:line:col")`` (a sample of half
      the number mutants, every literal mutated once: the run fits in an hour on two shared cores);
    - the boundary and the negation of comparisons: ``<`` <-> ``<=``, ``>`` <-> ``>=``, ``==`` <-> ``!=``;
    - offsets: ``+`` <-> ``-`` where an operand is a numeric literal (``n - 1``, ``u + 0.5``);
    - the sign of a literal: unary ``-`` -> ``+`` before a number (``-1.0``, ``-mu``'s literal kin).

skipped
    - every other operator (binary operators between variables, ``is``/``in``, booleans, loops, ...);
    - literals that index or slice an array (``x[:, 0]``, ``T[:3, :3]``), name an axis (``axis=-1``)
      or a shape (``reshape(-1, 3)``, ``np.eye(3)``, ``shape=(3,)``), count the axes
      (``range(3)``) or the corners of a cell (``for a in (0, 1)``): structure, not constants; a
      wrong one fails on shapes;
    - anything inside a ``raise`` statement (error messages);
    - the configuration tables' validation and plumbing (``__post_init__``, JSON conversion, the test
      scale ``FlowNet3DConfig.small``): not numbers of the contract, tested by ``tests/``;
    - helpers no protocol function calls (`NOT_IN_PROTOCOL`: the energies, ``empty_volume``, ...)
      and the ``return_info`` extras (ICP's and the baselines' diagnostics): outside the protocol;
    - `PENDING`: lines with a known bug that another change fixes (their mutants are left for then).
"""
from __future__ import annotations

import argparse
import re
import sys
import zlib
from pathlib import Path

import parso

KEEP_OPERATORS = re.compile(r"core/(NumberReplacer|ReplaceComparisonOperator_(Lt_LtE|LtE_Lt|Gt_GtE|GtE_Gt|Eq_NotEq"
                            r"|NotEq_Eq)|ReplaceBinaryOperator_(Add_Sub|Sub_Add)|ReplaceUnaryOperator_USub_UAdd)$")
#: file -> functions whose body is not a constant of the contract (validation, plumbing, test scale)
SKIP_FUNCTIONS = {
    "flownet3d_config.py": {"_int_tuple", "__post_init__", "small", "to_dict", "from_dict", "to_json", "from_json",
                            "dataclass_from_dict", "read_weights_npz", "tuples"},
    "pipeline_config.py": {"__post_init__", "shape"},
}
#: file -> helpers that no function of the protocol calls (the energies, whose gradients the solvers
#: use and tests/ check against them; a volume constructor; voxel centres): outside the port contract
NOT_IN_PROTOCOL = {
    "tsdf.py": {"empty_volume", "voxel_centres"},
    "refine.py": {"refine_energy", "refine_energy_grad", "_check_mask"},
    "baselines.py": {"data_energy", "killing_energy", "smoothness_energy", "level_set_energy"},
}
#: file -> source text of statements whose mutants are pending (a known bug, fixed elsewhere)
PENDING: dict[str, list[str]] = {}   # none now: extract_mesh's observed-cube mask is fixed
AXIS_KEYWORDS = {"axis", "axes", "keepdims", "shape"}
#: calls whose literal arguments are shapes, axes or counts of dimensions, not constants of the contract
SHAPE_CALLS = {"reshape", "moveaxis", "range", "eye", "zeros", "ones", "empty", "full", "transpose", "swapaxes"}


def _functions(leaf) -> list[str]:
    out, node = [], leaf.parent
    while node is not None:
        if node.type in ("funcdef", "classdef"):
            out.append(node.name.value)
        node = node.parent
    return out


def _inside(leaf, kind: str) -> bool:
    node = leaf.parent
    while node is not None:
        if node.type == kind:
            return True
        node = node.parent
    return False


def _in_return_info(leaf) -> bool:
    node = leaf.parent
    while node is not None:
        if node.type == "if_stmt" and node.children[1].type == "name" and node.children[1].value == "return_info":
            return True
        node = node.parent
    return False


def _is_index_or_axis(number) -> bool:
    """A literal (possibly signed) used as a subscript index, slice bound or ``axis=`` value."""
    node = number
    if node.parent is not None and node.parent.type == "factor":
        node = node.parent
    parent = node.parent
    while parent is not None and parent.type in ("subscript", "subscriptlist", "sliceop"):
        node, parent = parent, parent.parent
    if parent is not None and parent.type == "trailer" and parent.children[0] == "[":
        return True
    return (parent is not None and parent.type == "argument" and parent.children[0].type == "name"
            and parent.children[0].value in AXIS_KEYWORDS)


def _is_structure(number) -> bool:
    """A literal in a shape, an axis list, a loop over the three axes or the 0/1 corners of a cell:
    ``reshape(-1, 3)``, ``range(3)``, ``np.eye(3)``, ``shape=(3,)``, ``for a in (0, 1)``."""
    node = number.parent
    while node is not None and node.type in ("factor", "testlist_gexp", "atom", "arglist", "exprlist",
                                             "testlist_star_expr"):
        node = node.parent
    if node is None:
        return False
    if node.type == "trailer" and node.children[0] == "(":
        name = node.get_previous_sibling()
        return name is not None and getattr(name, "type", "") in ("name", "trailer") and \
            (name.value if name.type == "name" else name.children[-1].value) in SHAPE_CALLS
    if node.type == "argument" and node.children[0].type == "name" and node.children[0].value in AXIS_KEYWORDS:
        return True
    return node.type == "for_stmt" and number.start_pos > node.children[2].start_pos


def _is_number_operand(node) -> bool:
    if node.type == "number":
        return True
    return node.type == "factor" and node.children[-1].type == "number"


def _statement_text(leaf) -> str:
    node = leaf
    while node.parent is not None and node.parent.type not in ("simple_stmt", "file_input", "suite"):
        node = node.parent
    return node.get_code().strip()


def reason_to_skip(module, operator: str, pos: tuple[int, int], filename: str, occurrence: int | None = None) -> str | None:
    """Why the mutant at `pos` is not one of the constants of the contract, or None to keep it."""
    if not KEEP_OPERATORS.match(operator):
        return "operator not in the run"
    leaf = module.get_leaf_for_position(pos)
    if leaf is None:
        return "no leaf at the position"
    if _inside(leaf, "raise_stmt"):
        return "inside a raise statement (an error message)"
    skipped = SKIP_FUNCTIONS.get(filename, set()) & set(_functions(leaf))
    if skipped:
        return f"in {sorted(skipped)[0]} (validation or plumbing of a table)"
    outside = NOT_IN_PROTOCOL.get(filename, set()) & set(_functions(leaf))
    if outside:
        return f"in {sorted(outside)[0]}, which no protocol function calls"
    if _in_return_info(leaf):
        return "in a return_info branch (an extra of the reference, not in the protocol)"
    text = _statement_text(leaf)
    for pending in PENDING.get(filename, ()):
        if text.startswith(pending):
            return "pending: a known bug on this line"
    if operator == "core/NumberReplacer":
        if occurrence is not None and zlib.crc32(f"{filename}:{pos[0]}:{pos[1]}".encode()) % 2 != occurrence % 2:
            return "sampled out: the other offset of this literal is run"
        if _is_index_or_axis(leaf):
            return "an index, slice bound or axis"
        if _is_structure(leaf):
            return "a shape, axis count or corner loop"
    elif operator.startswith("core/ReplaceBinaryOperator"):
        siblings = leaf.parent.children
        i = siblings.index(leaf)
        if not any(_is_number_operand(s) for s in (siblings[i - 1], siblings[i + 1])):
            return "offset between variables"
    elif operator.startswith("core/ReplaceUnaryOperator"):
        operand = leaf.parent.children[-1]
        if operand.type != "number":
            return "sign of a variable"
        if _is_index_or_axis(operand) or _is_structure(operand):
            return "an index, slice bound, shape or axis"
    return None


def main(argv=None) -> int:
    from cosmic_ray.work_db import use_db
    from cosmic_ray.work_item import WorkerOutcome, WorkResult

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("session")
    args = parser.parse_args(argv)
    modules: dict[str, object] = {}
    kept = skipped = 0
    with use_db(args.session) as db:
        for item in list(db.pending_work_items):
            why = None
            for m in item.mutations:
                path = str(m.module_path)
                if path not in modules:
                    modules[path] = parso.parse(Path(path).read_text())
                why = why or reason_to_skip(modules[path], m.operator_name, tuple(m.start_pos), Path(path).name,
                                            m.occurrence)
            if why:
                db.set_result(item.job_id, WorkResult(output=f"restrict: {why}", worker_outcome=WorkerOutcome.SKIPPED))
                skipped += 1
            else:
                kept += 1
    print(f"restrict: {kept} mutants kept, {skipped} skipped")
    return 0


if __name__ == "__main__":
    sys.exit(main())

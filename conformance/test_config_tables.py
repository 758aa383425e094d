"""The contract's tables (`conformance.config_tables`): the reference's defaults are the stored ones.

The FlowNet3D layer table and the reconstruction pipeline's numbers are read by a port, not computed;
this pins each of their defaults to ``conformance/cases/tables.json``, so that a changed default fails
here, naming the entry, until the contract is regenerated (``python -m conformance.generate``).
"""
from __future__ import annotations

from .config_tables import differences, load_tables, tables


def test_tables_are_the_stored_ones():
    problems = differences(tables(), load_tables())
    assert not problems, "the reference's tables differ from conformance/cases/tables.json:\n" + "\n".join(problems)

"""`pytest conformance/`: validate any implementation of FlowNet3D++ (a "port") against the reference.

A port is a module named by ``CONFORMANCE_PORT=pkg.module`` exposing any subset of the functions of
docs/SPECIFICATION.md / PROTOCOL.md, NumPy in and NumPy out. Golden cases (``conformance/cases/``, written by
``python -m conformance.generate``) and live Hypothesis cases compare it with `reference`, function
by function; see README.md.
"""

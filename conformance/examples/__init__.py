"""Worked examples of ports (conformance/README.md)."""

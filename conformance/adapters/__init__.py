"""Adapters that present an implementation as a NumPy-in, NumPy-out port (PROTOCOL.md)."""

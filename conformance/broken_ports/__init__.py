"""Deliberately broken ports: the reference with one function wrong each, for the suite's self-test."""

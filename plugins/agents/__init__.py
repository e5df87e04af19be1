"""Builtin agents."""

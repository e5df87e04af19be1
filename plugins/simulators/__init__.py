"""Builtin simulators."""

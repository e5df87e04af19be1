"""Builtin interfaces."""

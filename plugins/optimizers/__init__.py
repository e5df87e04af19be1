"""Builtin optimizers."""

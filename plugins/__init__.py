"""Builtin plugins of hevo, registered through the same hooks as third-party ones."""

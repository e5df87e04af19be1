"""Shipped harnesses (package data); `hevo init DIR` copies one."""

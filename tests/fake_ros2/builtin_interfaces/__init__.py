"""Fake ``builtin_interfaces`` (tests only)."""

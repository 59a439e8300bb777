"""Fake ``std_msgs`` (tests only)."""

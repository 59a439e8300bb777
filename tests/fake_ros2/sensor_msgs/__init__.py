"""Fake ``sensor_msgs`` (tests only)."""

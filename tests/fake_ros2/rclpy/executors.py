"""Fake ``rclpy.executors``: ``ExternalShutdownException``."""


class ExternalShutdownException(Exception):
    """The context was shut down from outside while spinning."""

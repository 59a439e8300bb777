"""Typed user-facing errors. Each message names the file (or argument) and the fix."""

from __future__ import annotations


class DiffsscError(Exception):
    """Base class: the CLI prints these without a traceback and exits with code 2."""


class InputError(DiffsscError, ValueError):
    """Bad input data (a scan, label, pose or voxel file, or an argument value)."""


class ModelError(DiffsscError):
    """A model folder, ONNX file or manifest that cannot be used."""

"""Torch-free DiffSSC runtime: geometry and kernel maps, schedules, samplers, formats,
metrics, synthetic data and the onnxruntime pipeline. Depends on numpy + onnxruntime only."""

__version__ = "0.1.0"

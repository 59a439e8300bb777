"""The four DiffSSC nets: condition encoder, denoiser, refiner, segmenter (export-safe)."""

from .condition import ConditionEncoder
from .denoiser import Denoiser, DenoiserAdapter, DiffusionModel, complete_scan, make_adapter, maps_to_torch
from .refiner import Refiner, squared_chamfer_distance
from .segmenter import Segmenter, class_weights, segmentation_loss

__all__ = [
    "ConditionEncoder", "Denoiser", "DiffusionModel", "DenoiserAdapter", "complete_scan", "make_adapter",
    "maps_to_torch", "Refiner", "squared_chamfer_distance", "Segmenter", "class_weights",
    "segmentation_loss",
]

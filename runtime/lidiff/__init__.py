"""LiDiff-family completion (LiDiff, ScoreLiDAR) on numpy + onnxruntime: graph inputs and the
sampling pipeline of imported MinkowskiEngine weights (``diffssc import lidiff``)."""

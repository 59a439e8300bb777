"""Torch-free DiffSSC runtime (numpy + onnxruntime + scipy).

Sub-packages: ``sparse`` (voxels, kernel maps, conv plans, pyramids, the denoiser's inputs),
``io`` (SemanticKITTI, SSC, PLY and NPZ files, classes, atomic writes), ``model`` (the
manifest, onnxruntime sessions, the shipped model), ``sampling`` (noise schedules, samplers,
the reverse loop, distillation targets), ``scoring`` (SSC metrics, evaluation, ground truth,
the segmenter's scores, synthetic-against-real statistics), ``runs`` (dataset runs, their
journal and lock, Ray), ``lidiff`` (imported LiDiff-family models) and ``synth`` (the synthetic
world). The modules at the top are the completion pipeline and its stages (options, outputs,
logits, upsampling, refinement, visibility carving, the support gate and its calibration).
"""

__version__ = "0.1.0"

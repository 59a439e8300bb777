"""The data-dependent half of the sparse core, in numpy: voxel keys, voxelization, kernel maps,
conv plans, the pyramid of a sparse UNet, nearest-neighbour queries and the denoiser's inputs.

Everything data-dependent (hashing, neighbour search, voxelization) happens here and enters the
ONNX graphs as integer index tensors (docs/design.md, "The export-friendly sparse core"); the
torch modules and the exported graphs read the same tensors.
"""

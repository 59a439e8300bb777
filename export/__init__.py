"""torch -> ONNX export of the DiffSSC graphs, manifest, and export-and-verify."""

"""An exported model folder: its manifest (``manifest``), its onnxruntime sessions
(``sessions``) and the model that ships with the package (``shipped``)."""

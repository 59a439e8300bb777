"""An exported model folder: its manifest (``manifest``), its onnxruntime sessions
(``sessions``), the folder loaded for the stages (``bundle``) and the model that ships with the
package (``shipped``)."""

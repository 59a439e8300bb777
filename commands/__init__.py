"""The command handlers of the ``diffssc`` console script (torch-free).

``diffssc.cli`` parses the command line and dispatches here; each handler turns its flags into
the typed objects of the library (``diffssc_runtime``) and reports. The library itself holds no
argument parsing.
"""

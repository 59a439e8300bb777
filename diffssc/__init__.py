"""DiffSSC in PyTorch: sparse modules, models, diffusion, losses, data and training.

Importing this package does not import torch; the submodules that need it do.
"""

__version__ = "0.1.0"

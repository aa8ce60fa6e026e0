"""C2F-ARM-BC, the paper's coarse-to-fine 3D ConvNet baseline: ``config.py`` and ``modeling.py``."""

"""Image-BC (CNN) and Image-BC (ViT), the paper's image-to-action baselines: ``config.py`` and
``modeling.py``."""

"""RVT / RVT-2, the multi-view heatmap successor of PerAct: ``config.py`` (the views, the
transformer, the heatmap target, the optimiser, the presets) and ``modeling.py`` (renderer,
network, policy and the method)."""

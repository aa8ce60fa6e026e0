"""PerAct (Shridhar et al. 2022): ``config.py`` (the network, its extensions, targets and optimiser,
and the presets) and ``modeling.py`` (the Perceiver-Actor network, its policy and the method)."""

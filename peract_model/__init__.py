"""The methods: one package each (``peract/``, ``image_bc/``, ``c2farm/``: a ``config.py`` and a
``modeling.py``), named in ``registry.py``; the pieces they share (``method.py``, ``policy.py``,
``losses.py``, ``optim.py``, ``layers.py``, ``attention.py``, ``fast_ops.py``, ``device.py``) and
checkpoint storage (``checkpoint.py``).

    from peract_model.peract.config import PRESETS
    from peract_model.peract.modeling import PerceiverActor, PerActPolicy
    model = PerceiverActor(PRESETS["cpu"])
    out = model(voxels, proprio, lang_tokens, lang_mask)      # dict of Q-logits
    action = PerActPolicy(model).act(voxels, proprio, lang_tokens, lang_mask)
"""

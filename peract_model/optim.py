"""The optimiser a method's config carries: LAMB with a learning-rate schedule (one dataclass, shared
by every method; each preset picks its values)."""
from __future__ import annotations

import math
from dataclasses import dataclass

from peract_data.errors import ArtifactError

LR_SCHEDULES = ("constant", "wsd", "warmup_cosine")
WSD_DECAY_FRACTION = 0.25
"""Share of the iterations over which the "wsd" schedule decays linearly to 0."""
WARMUP_FRACTION = 0.05
"""Share of the iterations over which the "warmup_cosine" schedule ramps linearly up to lr (RVT's warm-up)."""
COSINE_FINAL_FRACTION = 0.01
"""Where the "warmup_cosine" schedule ends, as a fraction of lr (RVT's cosine decay to lr / 100)."""


@dataclass(frozen=True)
class Optimizer:
    """LAMB's settings; the defaults are the paper's (the reference code's)."""

    lr: float = 5e-4
    """LAMB learning rate (the reference's)."""
    lr_schedule: str = "constant"
    """"constant" (the reference's); "wsd": constant, then linear to 0 over the last quarter;
    "warmup_cosine": linear warm-up, then cosine decay to lr / 100 (RVT's)."""
    weight_decay: float = 1e-6
    """LAMB weight decay (the reference's)."""

    def validate(self) -> "Optimizer":
        """``self``; ArtifactError naming the option for a bad value (a NaN would train to NaN weights)."""
        for name in ("lr", "weight_decay"):
            check_finite(getattr(self, name), name)
        if self.lr <= 0:
            raise ArtifactError(f"--lr must be > 0, got {self.lr}")
        if self.weight_decay < 0:
            raise ArtifactError(f"--weight-decay must be >= 0, got {self.weight_decay}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ArtifactError(f"--lr-schedule must be one of {', '.join(LR_SCHEDULES)}, got {self.lr_schedule!r}")
        return self

    def learning_rate(self, step: int, iterations: int) -> float:
        """The learning rate of 0-based ``step`` in a run of ``iterations`` steps."""
        if self.lr_schedule == "wsd":
            decay_steps = max(1, round(WSD_DECAY_FRACTION * iterations))
            return self.lr * min(1.0, (iterations - step) / decay_steps)
        if self.lr_schedule == "warmup_cosine":
            warmup = max(1, round(WARMUP_FRACTION * iterations))
            if step < warmup:
                return self.lr * (step + 1) / warmup
            done = (step - warmup) / max(1, iterations - warmup - 1)
            low = self.lr * COSINE_FINAL_FRACTION
            return low + (self.lr - low) * 0.5 * (1.0 + math.cos(math.pi * min(1.0, done)))
        return self.lr

    def build(self, parameters):
        """LAMB over ``parameters`` (pytorch-optimizer's)."""
        from pytorch_optimizer import Lamb  # heavy: imported by the training loop only

        return Lamb(parameters, lr=self.lr, weight_decay=self.weight_decay)


FLOAT32_MAX = 3.4028234663852886e38
"""The largest float32: the weights, and every number the optimiser multiplies them by, are float32."""


def check_finite(value, name: str) -> None:
    """ArtifactError naming ``--name`` unless ``value`` is a finite number (not a bool) that float32
    can hold (a larger one overflows inside the optimiser's step)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ArtifactError(f"--{name.replace('_', '-')} must be a finite number, got {value!r}")
    if abs(value) > FLOAT32_MAX:
        raise ArtifactError(f"--{name.replace('_', '-')} must be within float32's range (|x| <= 3.4e38), got {value!r}")


__all__ = ["Optimizer", "LR_SCHEDULES", "WSD_DECAY_FRACTION", "WARMUP_FRACTION", "COSINE_FINAL_FRACTION", "check_finite"]

"""Seeds for demonstrations: one place that defines the disjoint train/val/test ranges.

Episode ``e`` (0-based index within its task), attempt ``a`` (0-based) of a run with base seed
``s`` and ``max_attempts`` attempts per episode gets the seed::

    SPLIT_SEED_RANGES[split][0] + s + e * max_attempts + a

It depends only on these numbers, never on the worker count or the shard, so any way of cutting a
run into processes or shards records the same demonstrations. Every seed is checked to stay inside
its split's range, so the train, val and test splits can never share a scene.

Note: two runs that differ only in the base seed ``s`` draw shifted, overlapping sequences (seed 1's
episode 0 attempt 0 is seed 0's episode 0 attempt 1). Use base seeds that are far apart (e.g.
multiples of 100_000) when you want disjoint data sets within one split.
"""
from __future__ import annotations

from .errors import ArtifactError

# [start, stop) per split.
SPLIT_SEED_RANGES: dict[str, tuple[int, int]] = {
    "train": (0, 1_000_000),
    "val": (1_000_000, 2_000_000),
    "test": (2_000_000, 3_000_000),
}

SPLITS: tuple[str, ...] = tuple(SPLIT_SEED_RANGES)


class SeedRangeError(ArtifactError):
    """A computed seed would leave its split's range (and could collide with another split)."""


def _check_ranges_disjoint() -> None:
    spans = sorted(SPLIT_SEED_RANGES.values())
    for (a0, a1), (b0, b1) in zip(spans, spans[1:]):
        if not (a0 < a1 <= b0 < b1):
            raise AssertionError(f"SPLIT_SEED_RANGES overlap: {SPLIT_SEED_RANGES}")


_check_ranges_disjoint()


VARIATION_MODES: tuple[str, ...] = ("seeded", "balanced")
"""How demos pick their variation: ``seeded`` draws it from the episode's seed (as an evaluation
episode does), ``balanced`` deals the variations out in shuffled rounds (:func:`balanced_variation`)."""


def balanced_variation(num_variations: int, base_seed: int, task: str, episode_index: int) -> int:
    """The variation of episode ``episode_index`` of ``task`` when variations are dealt out evenly:
    each round of ``num_variations`` consecutive episodes holds every variation once, in an order
    shuffled per round from (base seed, task, round). So 10 demos of a 4-variation task hold each
    variation 2 or 3 times, where 10 seeded draws leave one out 22 % of the time, and 10 demos of a
    50-variation task hold 10 different ones. Depends on these numbers only (not on shards,
    workers or retries: a retried episode keeps its variation)."""
    if num_variations < 1:
        raise ArtifactError(f"num_variations must be >= 1, got {num_variations}")
    import zlib

    import numpy as np

    rnd, pos = divmod(int(episode_index), int(num_variations))
    rng = np.random.default_rng([int(base_seed), zlib.crc32(task.encode()), rnd])
    return int(rng.permutation(num_variations)[pos])


def check_split(split: str) -> None:
    if split not in SPLIT_SEED_RANGES:
        raise ArtifactError(f"unknown split {split!r}; use one of {', '.join(SPLITS)}")


def episode_seed(split: str, base_seed: int, episode_index: int, attempt: int, max_attempts: int) -> int:
    """The seed of one attempt at one episode; raises SeedRangeError if it leaves the split's range."""
    check_split(split)
    if max_attempts < 1:
        raise ArtifactError(f"max_attempts must be >= 1, got {max_attempts}")
    if not 0 <= attempt < max_attempts:
        raise ArtifactError(f"attempt must be in [0, {max_attempts}), got {attempt}")
    if episode_index < 0:
        raise ArtifactError(f"episode index must be >= 0, got {episode_index}")
    if base_seed < 0:
        raise SeedRangeError(f"seed must be >= 0, got {base_seed}; pass a non-negative --seed")
    start, stop = SPLIT_SEED_RANGES[split]
    seed = start + base_seed + episode_index * max_attempts + attempt
    if not start <= seed < stop:
        raise SeedRangeError(
            f"seed {seed} for {split} episode {episode_index} attempt {attempt} leaves the {split} "
            f"range [{start}, {stop}); use a smaller --seed, fewer --episodes or fewer attempts per episode"
        )
    return seed


def last_seed(split: str, base_seed: int, episodes: int, max_attempts: int) -> int:
    """The largest seed a run can use; raises SeedRangeError if any would leave the range."""
    return episode_seed(split, base_seed, max(episodes - 1, 0), max_attempts - 1, max_attempts)


def split_of_seed(seed: int) -> str:
    """The split whose range holds ``seed`` (for checks on stored data)."""
    for name, (start, stop) in SPLIT_SEED_RANGES.items():
        if start <= seed < stop:
            return name
    raise SeedRangeError(f"seed {seed} lies in no split range {SPLIT_SEED_RANGES}")

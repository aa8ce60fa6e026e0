"""The policy interface every method's closed-loop agent shares (``stages.evaluate`` drives them all
the same way): :class:`GoalPolicy`. Each method's policy lives in its modeling module."""
from __future__ import annotations

import numpy as np
import torch

from peract_data.language import get_encoder
from peract_data.observation import EPISODE_LENGTH, fused_point_cloud, proprio_vector


class GoalPolicy:
    """What every method's policy shares (``stages.evaluate`` drives them all the same way): the
    checkpoint's data contract and the goal's language features, encoded once per goal. A policy
    adds ``observe(images, gripper_open, finger_positions, step) -> (observation, proprio,
    sparse voxels or None)`` and ``act_on_goal(observation, proprio, goal) -> dict`` with
    ``position`` (1, 3), ``quaternion`` (1, 4) xyzw, ``gripper_open``, ``ignore_collisions`` (1,),
    and where the method has them ``trans_index``, ``rot_bins``, ``q_trans``."""

    def __init__(self, contract: dict | None, no_language: bool):
        self.contract = contract
        self.no_language = no_language
        self.meta: dict = {}
        self._encoder = None
        self._lang: dict[str, tuple] = {}

    @property
    def encoder(self):
        """The contract's language encoder, loaded on first use: workers handed the goal
        features (:meth:`language` with ``features``) never load it."""
        if self._encoder is None:
            self._encoder = get_encoder(self.contract["language_encoder"])
        return self._encoder

    def language(self, goal: str, features: tuple | None = None):
        """(tokens (1, L, D), mask (1, L)) of ``goal``; ``features``: the encoder's (tokens, mask)
        for it when already computed. With ``no_language``: one neutral token, as in training."""
        if goal not in self._lang:
            tokens, mask = features if features is not None else self.encoder.encode([goal])[:2]
            tokens, mask = torch.from_numpy(np.asarray(tokens, np.float32)), torch.from_numpy(np.asarray(mask, bool))
            if self.no_language:
                tokens, mask = torch.zeros_like(tokens), torch.zeros_like(mask)
                mask[:, 0] = True
            self._lang[goal] = (tokens, mask)
        return self._lang[goal]


class PointCloudPolicy(GoalPolicy):
    """A policy that observes the fused point cloud of the contract's cameras (C2F-ARM-BC, RVT),
    as their training samples are built; ``model.cfg``: its network's config."""

    def __init__(self, model, contract: dict, no_language: bool):
        super().__init__(contract, no_language)
        self.model, self.cfg = model, model.cfg

    def observe(self, images: dict, gripper_open: bool, finger_positions, step: int):
        """((points (P, 3), RGB (P, 3)), proprio (1, 4), None)."""
        cams = self.contract["cameras"]
        cloud = fused_point_cloud(*([getattr(images[c], n) for c in cams] for n in ("depth", "intrinsics",
                                                                                 "extrinsics", "rgb")))
        length = int(self.contract.get("episode_length", EPISODE_LENGTH))
        return cloud, torch.from_numpy(proprio_vector(gripper_open, finger_positions, step, length))[None], None


__all__ = ["GoalPolicy", "PointCloudPolicy"]

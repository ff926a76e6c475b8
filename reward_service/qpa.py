"""QPA's data augmentation (Hu et al., ICLR 2024): the CE term on random temporal crops.

QPA's reward training on DMC (reward_model.py, train_reward_iter with data_aug_ratio = 20)
repeats every labelled pair 20 times, each copy with its own crop: one length
L = H - U{5..15} for both segments of the copy, independent starts in [0, H - L] (its
get_cropping_mask), the label kept. Its Meta-World runs train without it. QPA's other two
pieces live where their data is: the policy-aligned query window in the bank
(`TrajectoryBank.eligible(recent=...)`), the hybrid replay in the learner
(`ReplayBuffer.sample_hybrid_indices`).
"""

from __future__ import annotations

import numpy as np
import torch


def crop_masks(
    shape: tuple[int, ...], length: int, shorter_min: int, shorter_max: int, rng: np.random.Generator
) -> tuple[torch.Tensor, torch.Tensor]:
    """Masks `[*shape, length]` for the two segments of each copy of a pair: a window of
    length - U{shorter_min..shorter_max} steps, shared by both, at independent starts."""
    keep = length - rng.integers(shorter_min, shorter_max + 1, size=shape)
    start0 = rng.integers(0, length - keep + 1)
    start1 = rng.integers(0, length - keep + 1)
    steps = np.arange(length)
    mask0 = (steps >= start0[..., None]) & (steps < (start0 + keep)[..., None])
    mask1 = (steps >= start1[..., None]) & (steps < (start1 + keep)[..., None])
    return torch.from_numpy(mask0.astype(np.float32)), torch.from_numpy(mask1.astype(np.float32))

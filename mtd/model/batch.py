"""The training batch contract and a generator of synthetic batches (tests, benchmarks).

A batch is a dict of numpy arrays (B windows of L steps, K tasks):

===============  ==================  ==========================================================
key              shape, dtype        meaning
===============  ==================  ==========================================================
``image``        (B, L, H, W, 3) u8  observation x_s
``action``       (B, L) int64        action taken at s - 1 that led to x_s (0 at episode start)
``task``         (B, L, K) float32   one-hot label of the window (the same at every step)
``reward``       (B, L) float32      the label's reward on arriving at x_s
``cont``         (B, L) float32      1 - task-terminal (0 or 1)
``mask``         (B, L) float32      0 or 1: weight of reward, continue and task losses;
                                     imagination starts only where 1
``valid``        (B, L) float32      1 on real steps, 0 on padding (image and KL losses)
``is_first``     (B, L) bool         episode start: the latent state resets here
===============  ==================  ==========================================================

Extra keys (``label``, ``start``, ``episode``) are ignored by the model.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np
import torch

__all__ = ["BATCH_KEYS", "random_batch", "batch_to_tensors"]

BATCH_KEYS = {
    "image": np.uint8, "action": np.int64, "task": np.float32, "reward": np.float32,
    "cont": np.float32, "mask": np.float32, "valid": np.float32, "is_first": np.bool_,
}


def random_batch(batch: int, length: int, num_tasks: int, num_actions: int,
                 image_shape=(64, 64, 3), seed: int = 0, padding: bool = True) -> dict:
    """A batch of the contract with learnable structure and all the special cases.

    Each window has a random label, a background colour and a bright square that moves one
    pixel per step (so images are predictable from the past); rewards are sparse, some
    windows contain an episode start (``is_first``) and a task-terminal step after which
    ``mask`` is 0, and with ``padding`` some windows end in padding (``valid``, ``mask``,
    ``cont`` and ``action`` 0 there, as the replay pads). Window 1 has an episode start in
    its middle, which the replay never makes (its windows lie in one episode) but which the
    model handles as DreamerV2's does: the latent state resets there.
    """
    rng = np.random.default_rng(seed)
    H, W, C = image_shape
    B, L = batch, length
    image = np.empty((B, L, H, W, C), np.uint8)
    background = rng.integers(0, 160, (B, 1, 1, C))
    side = max(2, H // 8)
    for b in range(B):
        y0, x0 = rng.integers(0, H - side), rng.integers(0, W - side)
        dy, dx = rng.choice([-1, 1], 2)
        img = np.broadcast_to(background[b], (L, H, W, C)).copy()
        for t in range(L):
            y = (y0 + dy * t) % (H - side)
            x = (x0 + dx * t) % (W - side)
            img[t, y:y + side, x:x + side] = 255
        image[b] = img
    label = rng.integers(0, num_tasks, B)
    task = np.zeros((B, L, num_tasks), np.float32)
    task[np.arange(B), :, label] = 1.0
    action = rng.integers(0, num_actions, (B, L)).astype(np.int64)
    reward = (rng.random((B, L)) < 0.1).astype(np.float32)
    cont = np.ones((B, L), np.float32)
    mask = np.ones((B, L), np.float32)
    valid = np.ones((B, L), np.float32)
    is_first = np.zeros((B, L), bool)
    is_first[0, 0] = True  # one window starts at the episode start
    if B > 1 and L > 2:  # an episode start in the middle of window 1
        is_first[1, L // 2] = True
    action[is_first] = 0
    if B > 2 and L > 3:  # task-terminal step in window 2; masked after it
        end = L // 3
        cont[2, end] = 0.0
        reward[2, end] = 1.0
        mask[2, end + 1:] = 0.0
    if padding and B > 3 and L > 3:  # window 3 ends in padding, as the replay pads
        pad = L - L // 4
        valid[3, pad:] = 0.0
        mask[3, pad:] = 0.0
        reward[3, pad:] = 0.0
        cont[3, pad:] = 0.0
        action[3, pad:] = 0
        image[3, pad:] = 0
    return {
        "image": image, "action": action, "task": task, "reward": reward, "cont": cont,
        "mask": mask, "valid": valid, "is_first": is_first,
        "label": label.astype(np.int64), "start": np.zeros(B, np.int64),
        "episode": np.arange(B, dtype=np.int64),
    }


def _checked(key: str, arr: np.ndarray, dtype) -> np.ndarray:
    """``arr`` in the contract's dtype; a cast that would change a value is refused."""
    if arr.dtype == dtype:
        return arr
    if dtype == np.float32:
        if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)
                or arr.dtype == np.bool_):
            raise ValueError(f"batch {key!r} must be float32, got {arr.dtype}")
        return arr.astype(dtype)
    if not (np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)
            or arr.dtype == np.bool_):
        raise ValueError(f"batch {key!r} must be {np.dtype(dtype).name}, got {arr.dtype}")
    out = arr.astype(dtype)
    if not np.array_equal(out, arr):
        bad = arr.reshape(-1)[np.flatnonzero(out.reshape(-1) != arr.reshape(-1))[0]]
        raise ValueError(f"batch {key!r} must hold {np.dtype(dtype).name} values, got {bad!r} "
                         f"({arr.dtype})")
    return out


def batch_to_tensors(batch: Mapping[str, np.ndarray], device: torch.device,
                     num_tasks: int | None = None, num_actions: int | None = None,
                     image_shape: tuple[int, ...] | None = None) -> dict:
    """The contract's arrays as tensors on ``device``.

    Checked: every key present; each array's full shape (B, L from ``action``; K and the image
    shape against ``num_tasks`` and ``image_shape`` when given); dtypes, cast only where no
    value changes (an ``action`` of 2.7 or an ``is_first`` of 0.5 is refused); actions in
    ``[0, num_actions)``; ``task`` a one-hot at every step; the float keys finite. The image
    values are not scanned (any uint8 is an image)."""
    missing = [k for k in BATCH_KEYS if k not in batch]
    if missing:
        raise KeyError(f"batch lacks key(s) {missing}; needs {list(BATCH_KEYS)}")
    shape = tuple(np.shape(batch["action"]))
    if len(shape) != 2:
        raise ValueError(f"batch 'action' must have shape (B, L), got {shape}")
    if 0 in shape:
        raise ValueError(f"batch has B={shape[0]} windows of L={shape[1]} steps; needs "
                         "B, L >= 1")
    image = np.shape(batch["image"])
    task = np.shape(batch["task"])
    want = {key: shape for key in BATCH_KEYS}
    want["image"] = shape + (tuple(image_shape) if image_shape is not None
                             else tuple(image[2:]) if len(image) == 5 else (-1, -1, 3))
    want["task"] = shape + ((int(num_tasks),) if num_tasks is not None
                            else task[2:] if len(task) == 3 else (-1,))
    out = {}
    for key, dtype in BATCH_KEYS.items():
        arr = np.asarray(batch[key])
        if arr.shape != want[key]:
            names = {"image": "(B, L, H, W, 3)", "task": "(B, L, K)"}.get(key, "(B, L)")
            raise ValueError(f"batch {key!r} has shape {arr.shape}; must be {names} = "
                             f"{want[key]}".replace("-1", "?"))
        arr = _checked(key, arr, dtype)
        if dtype == np.float32 and not np.isfinite(arr).all():
            raise ValueError(f"batch {key!r} holds non-finite values")
        if not arr.flags.writeable:
            arr = arr.copy()
        out[key] = arr
    action = out["action"]
    if action.size and (action.min() < 0 or (num_actions is not None
                                              and action.max() >= num_actions)):
        raise ValueError(f"batch 'action' must lie in [0, {num_actions or 'A'}), got values "
                         f"{action.min()} to {action.max()}")
    for key in ("cont", "mask", "valid"):  # design section 6: a step is masked or not
        bad = ~np.isin(out[key], (0.0, 1.0))
        if bad.any():
            b, t = np.argwhere(bad)[0]
            raise ValueError(f"batch {key!r} must be 0 or 1 at every step, got "
                             f"{out[key][b, t]:g} at window {b}, step {t}")
    t = out["task"]
    if t.size and not (np.isin(t, (0.0, 1.0)).all() and (t.sum(-1) == 1.0).all()):
        raise ValueError("batch 'task' must be a one-hot label at every step")
    return {key: torch.from_numpy(arr).to(device, non_blocking=True) for key, arr in out.items()}

"""A small world model (test preset, 32x32 images) and a random batch for its loss."""

from __future__ import annotations

import subprocess
import sys

import torch

from mtd.config import load_config
from mtd.model.batch import batch_to_tensors, random_batch
from mtd.model.nets import init_weights
from mtd.model.rssm import uniform
from mtd.model.worldmodel import WorldModel


def small_world_model(batch: int, length: int):
    """(cfg, world model, batch tensors, posterior uniforms): 3 tasks, 5 actions, seed 0."""
    cfg = load_config("test", ["model.encoder_kernels=[4,4,4]", "model.decoder_kernels=[5,6,6]"])
    torch.manual_seed(0)
    wm = WorldModel(cfg, 3, 5, (32, 32, 3))
    init_weights(wm)
    data = batch_to_tensors(random_batch(batch, length, 3, 5, (32, 32, 3)), torch.device("cpu"))
    noise = uniform((length, batch, cfg.model.stoch), torch.Generator().manual_seed(0))
    return cfg, wm, data, noise


def fresh_python(code: str) -> str:
    """The stdout of ``code`` run in a fresh interpreter (for process-wide state: allocator
    settings, thread pools)."""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, check=True)
    return out.stdout

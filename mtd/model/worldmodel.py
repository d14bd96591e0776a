"""The MT-Dreamer world model and its loss (paper section 3.1 with the masks of design section 6).

Loss over a batch of windows, every term a weighted mean over steps:

====================  ======================================================  =========
term                  per-step negative log-likelihood                        weight
====================  ======================================================  =========
image                 ``0.5 * sum_pixels (decoder(h, z) - x)^2``              ``valid``
reward                ``0.5 * (reward_head(h, z) - tanh(r))^2``               ``mask``
cont                  Bernoulli NLL of ``cont`` under ``cont_head(h, z)``      ``mask``
task                  categorical NLL of the label under ``task_head(h, z)``  ``mask``
kl                    KL balancing 0.8 of posterior and prior                 ``valid``
====================  ======================================================  =========

``model_loss = sum(scale_term * term)`` with the scales of :class:`mtd.config.LossConfig`.
"""

from __future__ import annotations

from typing import Mapping

import torch
from torch import nn

from mtd.config import Config
from mtd.model import fused
from mtd.model import losses as L
from mtd.model.nets import MLP, Decoder, Encoder, set_conv_memory_format
from mtd.model.rssm import RSSM

__all__ = ["WorldModel", "preprocess_images"]


def preprocess_images(image: torch.Tensor, channels_last: bool) -> torch.Tensor:
    """uint8 (N, H, W, 3) -> float32 (N, 3, H, W) in [-0.5, 0.5] (DreamerV2's ``x/255 - 0.5``).

    The result is a permuted view of the NHWC data, i.e. channels_last in memory; for the
    plain path it is made NCHW-contiguous.
    """
    x = (image.float() / 255.0 - 0.5).permute(0, 3, 1, 2)
    return x if channels_last else x.contiguous()


class WorldModel(nn.Module):
    def __init__(self, cfg: Config, num_tasks: int, num_actions: int, image_shape):
        super().__init__()
        m = cfg.model
        self.image_shape = tuple(image_shape)
        self.encoder = Encoder(image_shape, m.cnn_depth, m.encoder_kernels, m.act, m.norm)
        self.rssm = RSSM(m.deter, m.hidden, m.stoch, m.classes, self.encoder.out_dim,
                         num_tasks, num_actions, m.act, m.norm)
        feat = m.deter + m.stoch * m.classes
        self.feat_dim = feat
        self.decoder = Decoder(feat, image_shape, m.cnn_depth, m.decoder_kernels, m.act, m.norm)
        head = dict(layers=m.mlp_layers, units=m.mlp_units, act=m.act, norm=m.norm)
        self.reward = MLP(feat, 1, **head)
        self.cont = MLP(feat, 1, **head)
        self.task = MLP(feat, num_tasks, **head)
        self.channels_last = False
        self.compiled: dict = {}  # torch.compile'd training-path callables (run.compile)

    def compile(self) -> None:
        """torch.compile the training path's convolution stacks and the posterior loop's step
        (fixed B*L and B shapes; acting keeps the eager modules, whose batch sizes vary). The
        step runs where the fused CPU loop (:mod:`mtd.model.observe_loop`) does not apply:
        on CUDA, one graph per step in place of ~88 PyTorch ops forward and backward."""
        # the process-wide kernel flags, resolved lazily, first: traced while unset, they would
        # cost each compiled graph a recompilation at its second call (dynamo guards on them)
        fused.numba_available()
        fused.fused_available()
        self.compiled = {"encoder": torch.compile(self.encoder, dynamic=False),
                         "decoder": torch.compile(self.decoder, dynamic=False),
                         "observe_step": torch.compile(self.rssm.observe_step, dynamic=False)}

    def set_channels_last(self, on: bool) -> None:
        self.channels_last = on
        self.decoder.channels_last = on
        fmt = torch.channels_last if on else torch.contiguous_format
        set_conv_memory_format(fmt, self.encoder, self.decoder)

    def embed(self, image: torch.Tensor) -> torch.Tensor:
        """Images (..., H, W, 3), uint8 or already preprocessed float -> embeddings (..., E),
        all images in one batch."""
        lead = image.shape[:-3]
        x = image.reshape(-1, *image.shape[-3:])
        if x.dtype == torch.uint8 and _cpu_bf16_autocast() and fused.images_fusable(x):
            x = fused.preprocess_bf16(x)  # what the first convolution would cast to, directly
        else:
            x = _target(x)
        x = x.permute(0, 3, 1, 2)  # NCHW view of NHWC memory: channels_last
        if not self.channels_last:
            x = x.contiguous()
        return self.compiled.get("encoder", self.encoder)(x).reshape(*lead, -1)

    def loss(self, data: Mapping[str, torch.Tensor], noise: torch.Tensor, cfg: Config):
        """World-model loss of a batch (tensors of the batch contract, see :mod:`mtd.model`).

        ``noise`` (L, B, stoch) are the posterior's sampling uniforms. Returns
        ``(model_loss, metrics, (h, z))`` with metrics as 0-d tensors and the posterior states
        h (B, L, deter), z (B, L, zdim).
        """
        image, action = data["image"], data["action"]
        B, T = action.shape
        task, valid, mask = data["task"], data["valid"], data["mask"]
        # uint8 CPU images: the encoder's input and the image loss come straight from them
        # (mtd.model.fused); otherwise one float32 target serves both
        target = None if fused.images_fusable(image) else _target(image)
        embed = self.embed(image if target is None else target)  # (B, T, E)
        h, z, post = self.rssm.observe(embed, action, data["is_first"], task, noise,
                                       step=self.compiled.get("observe_step"))
        prior = self.rssm.prior_logits(h)  # all steps at once
        feat = torch.cat([h, z], -1)  # float32 (B, T, F)
        flat = feat.reshape(B * T, -1)
        decoder = self.compiled.get("decoder", self.decoder)
        recon = decoder(flat).permute(0, 2, 3, 1).reshape(image.shape)  # NHWC
        if target is None and recon.dtype in (torch.float32, torch.bfloat16):
            image_nll = fused.image_nll(recon, image)  # (B, T), target formed on the fly
        else:
            image_nll = L.image_nll(recon, _target(image) if target is None else target)
        reward = data["reward"]
        if cfg.behavior.reward_transform == "tanh":
            reward = torch.tanh(reward)
        reward_nll = L.gaussian_nll(self.reward(feat).squeeze(-1), reward)
        cont_nll = L.bernoulli_nll(self.cont(feat).squeeze(-1), data["cont"])
        task_logits = self.task(feat).float()
        task_nll = L.categorical_nll(task_logits, task)
        kl_loss, kl = L.kl_balance(post, prior, valid, cfg.loss.kl_balance, cfg.loss.kl_free)
        terms = {
            "image": L.masked_mean(image_nll, valid),
            # weight 0 after the label's first task-terminal step, and the same mean over
            # the real steps as the image and KL terms (the paper's sum over t)
            "reward": L.masked_mean(reward_nll, mask, valid),
            "cont": L.masked_mean(cont_nll, mask, valid),
            "task": L.masked_mean(task_nll, mask, valid),
            "kl": kl_loss,
        }
        lc = cfg.loss
        scales = {"image": lc.image_scale, "reward": lc.reward_scale, "cont": lc.cont_scale,
                  "task": lc.task_scale, "kl": lc.kl_scale}
        model_loss = sum(scales[k] * v for k, v in terms.items())
        with torch.no_grad():
            correct = (task_logits.argmax(-1) == task.argmax(-1)).float()
            metrics = {f"{k}_loss": v.detach() for k, v in terms.items()}
            metrics.update(
                model_loss=model_loss.detach(),
                kl=L.masked_mean(kl, valid),
                task_accuracy=L.masked_mean(correct, mask),
                post_entropy=L.masked_mean(_entropy(post), valid),
                prior_entropy=L.masked_mean(_entropy(prior), valid),
            )
        return model_loss, metrics, (h, z)


def _target(image: torch.Tensor) -> torch.Tensor:
    """The float32 image target ``x / 255 - 0.5`` (images already float are taken as such)."""
    return image.float() / 255.0 - 0.5 if image.dtype == torch.uint8 else image


def _cpu_bf16_autocast() -> bool:
    return torch.is_autocast_enabled("cpu") and torch.get_autocast_dtype("cpu") == torch.bfloat16


def _entropy(logits: torch.Tensor) -> torch.Tensor:
    logp = torch.log_softmax(logits.float(), -1)
    return -(logp.exp() * logp).sum((-2, -1))

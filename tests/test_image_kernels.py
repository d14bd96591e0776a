"""mtd.model.fused.preprocess_bf16 / image_nll: one pass over the uint8 images, the same values
as the float32 formulas of mtd.model.worldmodel and mtd.model.losses."""

import pytest
import torch

from mtd.model import fused
from mtd.model import losses as L

try:
    from model_helpers import small_world_model
except ImportError:  # tests imported as a package
    from tests.model_helpers import small_world_model

pytestmark = [pytest.mark.skipif(not fused.numba_available(), reason="needs numba"),
              pytest.mark.usefixtures("one_thread")]


def _images(*lead, h=9, w=7, seed=0):
    g = torch.Generator().manual_seed(seed)
    img = torch.randint(0, 256, (*lead, h, w, 3), dtype=torch.uint8, generator=g)
    img.view(-1)[:256] = torch.arange(256, dtype=torch.uint8)  # every value once
    return img


def test_preprocess_bf16_is_the_cast_of_the_float32_target():
    img = _images(3, 4)
    assert torch.equal(fused.preprocess_bf16(img), (img.float() / 255.0 - 0.5).bfloat16())
    with pytest.raises(ValueError, match="uint8 CPU images"):
        fused.preprocess_bf16(img.float())


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_image_nll_and_gradient_equal_the_float32_formula(dtype):
    img = _images(2, 5)
    target = img.float() / 255.0 - 0.5
    g = torch.randn(2, 5)
    mean = (torch.randn(img.shape) * 0.4).to(dtype)
    got_m = mean.clone().requires_grad_()
    got = fused.image_nll(got_m, img)
    (got * g).sum().backward()
    want_m = mean.clone().requires_grad_()
    want = L.image_nll(want_m, target)
    (want * g).sum().backward()
    assert got.dtype == torch.float32 and got.shape == (2, 5)
    torch.testing.assert_close(got, want, rtol=1e-6, atol=1e-5)
    assert got_m.grad.dtype == dtype
    torch.testing.assert_close(got_m.grad, want_m.grad, rtol=0, atol=0)  # same value, rounded once
    # channels_last decoder output: an NHWC view of NCHW-strided memory is made contiguous
    nchw = mean.permute(0, 1, 4, 2, 3).contiguous().permute(0, 1, 3, 4, 2)
    torch.testing.assert_close(fused.image_nll(nchw, img), want.detach(), rtol=1e-6, atol=1e-5)
    with pytest.raises(ValueError, match="of one shape"):
        fused.image_nll(mean[:1], img)


def test_world_model_loss_uses_the_image_kernels_with_the_same_loss(monkeypatch):
    from mtd.model import nets

    cfg, wm, data, noise = small_world_model(2, 4)
    # the decoder's product + overlap-add forward (numba too) rounds otherwise: not this test's
    monkeypatch.setattr(nets, "WINDOW_FORWARD_DTYPES", ())
    calls = []
    real_nll, real_pre = fused.image_nll, fused.preprocess_bf16
    monkeypatch.setattr(fused, "image_nll", lambda *a: calls.append("nll") or real_nll(*a))
    monkeypatch.setattr(fused, "preprocess_bf16", lambda *a: calls.append("pre") or real_pre(*a))
    losses = {}
    for kernels in (True, False):
        monkeypatch.setattr(fused, "_NUMBA", kernels)
        for bf16 in (False, True):
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                losses[kernels, bf16] = wm.loss(data, noise, cfg)[1]["image_loss"].item()
    assert calls == ["nll", "pre", "nll"]  # float32: the loss only; bf16: input and loss
    for bf16 in (False, True):
        assert losses[True, bf16] == pytest.approx(losses[False, bf16], rel=1e-6)

"""mtd.model.fused.transposed / windows / overlap_add: the numba layout kernels equal PyTorch."""

import pytest
import torch

from mtd.model import fused

pytestmark = pytest.mark.skipif(not fused.numba_available(), reason="needs numba")


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16, torch.float32])
@pytest.mark.parametrize("shape", [(1, 1), (3, 130), (129, 64), (200, 77)])
def test_transposed_equals_torch(dtype, shape):
    w = torch.randn(shape).to(dtype)
    got = fused.transposed(w)
    assert got.is_contiguous() and got.dtype == dtype
    assert torch.equal(got, w.t())
    assert torch.equal(fused.transposed(w.t()), w)  # a non-contiguous input too


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float32])
@pytest.mark.parametrize("size,kernel,stride", [((5, 5), (5, 5), (2, 2)),
                                                ((4, 3), (4, 3), (2, 1)),
                                                ((2, 2), (3, 3), (3, 3))])
def test_windows_equal_the_strided_view(dtype, size, kernel, stride):
    (H, W), (kh, kw), (sh, sw) = size, kernel, stride
    OH, OW = sh * (H - 1) + kh, sw * (W - 1) + kw
    x = torch.randn(3, OH + 1, OW, 7).to(dtype)  # one spare row: windows need not cover x
    want = x.as_strided((3, H, W, kh, kw, 7), ((OH + 1) * OW * 7, sh * OW * 7, sw * 7, OW * 7,
                                              7, 1))
    got = fused.windows(x, size, kernel, stride)
    assert got.shape == want.shape and torch.equal(got, want)
    assert got[1, H - 1, W - 1, kh - 1, kw - 1, 6] == x[1, OH - 1, OW - 1, 6]


def test_windows_that_do_not_fit_are_refused():
    with pytest.raises(ValueError, match="do not fit"):
        fused.windows(torch.zeros(1, 12, 13, 2), (5, 5), (5, 5), (2, 2))


def _overlap_add_reference(win, stride):
    N, H, W, kh, kw, C = win.shape
    sh, sw = stride
    out = torch.zeros(N, sh * (H - 1) + kh, sw * (W - 1) + kw, C, dtype=torch.float64)
    for i in range(H):
        for j in range(W):
            out[:, sh * i:sh * i + kh, sw * j:sw * j + kw] += win[:, i, j].double()
    return out


@pytest.mark.parametrize("size,kernel,stride", [((5, 5), (5, 5), (2, 2)),
                                                ((4, 3), (4, 3), (2, 1)),
                                                ((2, 2), (3, 3), (3, 3)),
                                                ((3, 3), (2, 2), (3, 3))])  # gaps between
def test_overlap_add_is_the_adjoint_of_windows(size, kernel, stride):
    (H, W), (kh, kw), (sh, sw) = size, kernel, stride
    torch.manual_seed(0)
    win = torch.randn(3, H, W, kh, kw, 7)
    bias = torch.randn(7)
    want = _overlap_add_reference(win, stride)
    got = fused.overlap_add(win, stride, bias)
    assert got.dtype == torch.float32 and got.shape == want.shape
    torch.testing.assert_close(got.double(), want + bias.double(), atol=1e-5, rtol=1e-5)
    # the adjoint: <windows(y), win> = <y, overlap_add(win)>
    y = torch.randn(want.shape, dtype=torch.float64)
    lhs = (fused.windows(y, size, kernel, stride) * win.double()).sum()
    assert abs(lhs - (y * fused.overlap_add(win, stride).double()).sum()) < 1e-6 * win.numel()
    # bf16: float32 sums rounded once, within half a bf16 step (2^-8 relative) of the exact sum
    wb = win.bfloat16()
    exact = _overlap_add_reference(wb, stride) + bias.double()
    got = fused.overlap_add(wb, stride, bias)
    assert got.dtype == torch.bfloat16
    assert ((got.double() - exact).abs() <= 2 ** -8 * exact.abs() + 1e-6).all()


def test_overlap_add_fallback_and_errors(monkeypatch):
    win = torch.randn(2, 3, 3, 4, 4, 5)
    want = fused.overlap_add(win, (2, 2), torch.ones(5))
    monkeypatch.setattr(fused, "_NUMBA", False)  # PyTorch adds instead of the kernel
    torch.testing.assert_close(fused.overlap_add(win, (2, 2), torch.ones(5)), want)
    with pytest.raises(ValueError, match=r"bias of shape \(5,\)"):
        fused.overlap_add(win, (2, 2), torch.ones(4))

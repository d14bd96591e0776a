"""mtd.model.fused.transposed / windows: the numba layout copies equal PyTorch's."""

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

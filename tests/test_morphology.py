"""Window maxima and disc dilation against torch's pooling and convolution."""
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from scipy import ndimage

from perception.morphology import dilate, window_max, window_min
from perception.occupancy import _disc


@pytest.mark.parametrize("k", [1, 2, 3])
def test_window_max_and_min_equal_pooling_with_replicate_padding(k):
    g = torch.Generator().manual_seed(k)
    x = torch.rand(4, 1, 23, 31, generator=g, dtype=torch.float64)
    x[x < 0.2] = math.inf  # infinities pass through as values
    padded = F.pad(x, (k, k, k, k), mode="replicate")
    assert torch.equal(window_max(x, k), F.max_pool2d(padded, 2 * k + 1, stride=1))
    assert torch.equal(window_min(x, k), -F.max_pool2d(-padded, 2 * k + 1, stride=1))
    labels = torch.randint(0, 5, (3, 9, 7), generator=g)  # integer labels, an image under 2k+1
    want = ndimage.maximum_filter(labels.numpy(), size=(1, 2 * k + 1, 2 * k + 1), mode="nearest")
    np.testing.assert_array_equal(window_max(labels, k).numpy(), want)


@pytest.mark.parametrize("radius", [1.2, 2.5, 4.1])
def test_dilate_by_a_disc_equals_convolution(radius):
    g = torch.Generator().manual_seed(int(radius * 10))
    mask = torch.rand(2, 40, 33, generator=g) < 0.03
    mask[0, 0, 0] = mask[1, -1, -1] = True  # at the borders
    kernel = _disc(radius, "cpu")
    m = kernel.shape[0] // 2
    want = F.conv2d(mask[:, None].float(), kernel[None, None], padding=m)[:, 0] > 0.5
    assert torch.equal(dilate(mask, kernel), want)


def test_dilate_refuses_a_kernel_that_is_not_a_disc():
    kernel = torch.ones(3, 3)
    kernel[1, 1] = 0
    with pytest.raises(ValueError, match="centred"):
        dilate(torch.zeros(5, 5, dtype=torch.bool), kernel)

"""The colour network's bf16 option: rounded matmuls, fp32 results, gradients in fp32."""

import pytest
import torch

from neuralsurf.errors import NeuralsurfError
from neuralsurf.field.color import ColorConfig, ColorNetwork
from neuralsurf.settings.config import TrainConfig, apply_overrides


def _inputs(n: int = 512, feature_dim: int = 16):
    g = torch.Generator().manual_seed(0)
    x = torch.rand(n, 3, generator=g) * 2 - 1
    normal = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=-1)
    view = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=-1)
    feature = torch.randn(n, feature_dim, generator=g)
    return x, normal, view, feature


def test_bf16_colour_is_close_to_fp32_but_rounded():
    torch.manual_seed(0)
    net = ColorNetwork(ColorConfig(hidden=64, layers=2), feature_dim=16, n_images=1)
    args = _inputs()
    ref = net(*args)
    net.cfg.precision = "bf16"
    out = net(*args)
    assert out.dtype == torch.float32
    diff = (out - ref).abs().max().item()
    assert 0 < diff < 1e-2, diff  # not bit-equal (bf16 ran), but within bf16 rounding
    out.sum().backward()
    grads = [p.grad for p in net.parameters()]
    assert all(g is not None and g.dtype == torch.float32 and g.isfinite().all() for g in grads)


def test_precision_is_a_setting():
    cfg = apply_overrides(TrainConfig(), ["model.color.precision=bf16"])
    assert cfg.model.color.precision == "bf16"
    with pytest.raises(NeuralsurfError, match="model.color.precision"):
        apply_overrides(TrainConfig(), ["model.color.precision=fp16"])

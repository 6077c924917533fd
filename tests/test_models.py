"""The networks' input features."""

import torch

from marl import models


def test_gap_features_are_gaussians_and_never_subnormal():
    """The radial-basis features are exp(-z^2 / 2) of the gap's distance z (in widths) from
    each centre, exactly 0 beyond the cutoff, and never a float32 subnormal (which would slow
    every matrix product that reads them) anywhere in the gap range or beyond it."""
    d_lower, d_upper = 5.0, 70.0
    f = models.GapFeatures([0, 1], d_lower, d_upper)
    x = torch.rand(20000, 2) * 1.4 - 0.2  # scaled gaps, a fifth beyond each end
    out = f(x)
    assert out.shape == (20000, 2 + f.n_out)
    assert torch.equal(out[:, :2], x)
    rbf = out[:, 2:].double().reshape(20000, 2, -1)
    d = d_lower + (d_upper - d_lower) * x.double()
    z = (d[..., None] - f.centres.double()) / f.width
    exact = torch.exp(-0.5 * z**2)
    assert float((rbf - exact).abs().max()) < 1e-6
    assert torch.all(rbf[z.abs() >= f.CUTOFF] == 0)
    inside = z.abs() < f.CUTOFF
    assert torch.all(rbf[inside] > 0)
    tiny = torch.finfo(torch.float32).tiny
    raw = out[:, 2:]
    assert not torch.any((raw != 0) & (raw.abs() < tiny)), "subnormal features"
    # Without the cutoff this range of gaps does reach the subnormals: the test can fail.
    plain = torch.exp(-0.5 * z.float() ** 2)
    assert torch.any((plain != 0) & (plain < tiny))

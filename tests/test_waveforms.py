"""Drive parameterizations: the force bound, the paper's wave as a point of each space."""

import numpy as np
import pytest

from agents.waveforms import FourierDrive, WaveDrive


def test_wave_drive_baseline_is_the_paper_wave():
    tau = np.linspace(0, 2 * np.pi, 13)
    for K in (1, 3):
        d = WaveDrive(6, K=K)
        np.testing.assert_allclose(d.actions(d.baseline(), tau),
                                   -np.sin(tau[:, None] + np.arange(6) * np.pi / 2), atol=1e-12)
        np.testing.assert_allclose(d.actions(d.baseline(), tau),
                                   FourierDrive(6, K).actions(FourierDrive(6, K).baseline(), tau),
                                   atol=1e-12)


def test_wave_drive_bound_phases_and_saturation():
    d = WaveDrive(6, K=3)
    lo, hi = d.bounds()
    assert d.dim == lo.size == hi.size == d.stds().size == 15
    rng = np.random.default_rng(3)
    tau = np.linspace(0, 2 * np.pi, 200)
    for _ in range(20):
        x = rng.uniform(lo, hi)
        assert np.abs(d.actions(x, tau)).max() <= x[0] + 1e-12
    x = d.baseline()
    x[1] = 1 / 6  # a wave of one domain length: phases i/6 turns
    np.testing.assert_allclose(d.phases(x), np.arange(6) / 6)
    a = d.actions(x, tau)
    np.testing.assert_allclose(a[:, 2], -np.sin(tau + 2 * np.pi * 2 / 6), atol=1e-12)
    x[8] = 4.0  # saturation: a near-square wave that spends most of the period at the bound
    sq = d.actions(x, tau)
    assert np.abs(sq).max() <= 1.0 + 1e-12
    assert np.mean(np.abs(sq) > 0.99) > 0.7 > np.mean(np.abs(a) > 0.99)


def test_wave_drive_rejects_bad_parameters():
    d = WaveDrive(6, K=1)
    with pytest.raises(ValueError, match="expected 11 values"):
        d.actions(np.zeros(3), np.zeros(1))
    x = d.baseline()
    x[4] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        d.actions(x, np.zeros(1))
    with pytest.raises(ValueError, match="K=0"):
        WaveDrive(6, K=0)


@pytest.mark.backends("torch-float64", "torch-float32")
def test_wave_drive_on_torch_is_the_same_drive(backend):
    """The drive's actions from a tensor of parameters (in the backend's dtype): numpy's to
    1e-14 in float64, to the fixture's rtol of the largest in float32 (measured 1.4e-6)."""
    import torch

    drive = WaveDrive(6, 3)
    x = drive.baseline() + np.random.default_rng(6).normal(0, 0.1, drive.dim)
    tau = np.linspace(0.0, 7.0, 13)
    want = drive.actions(x, tau)
    got = drive.actions(torch.tensor(x, dtype=getattr(torch, backend["dtype"])), tau)
    assert got.dtype == getattr(torch, backend["dtype"])
    tol = 1e-14 if backend["dtype"] == "float64" else backend["rtol"] * np.abs(want).max()
    assert np.abs(got.numpy() - want).max() <= tol

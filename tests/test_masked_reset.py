"""A failure or a reset of some pumps of a torch batch leaves the other pumps' autograd graphs
intact: the failed rows are replaced by a masked update, not by a detach of the batch. Pump 1
of a batch of two is driven out of the fluid mid-episode (a ParticleError, then the batch's
reset of that row); pump 0's gradient of its pumped volume equals its gradient alone."""

import numpy as np
import pytest

from micropump_env.pumps import PeristalticConfig
from micropump_env.pumps.peristaltic import BatchPeristalticPump

torch = pytest.importorskip("torch")

STEPS = 8  # fluid steps; pump 1 is pushed out of the fluid from step KICK on
KICK = 3
BLOW = 1e4  # times the paper's drive amplitude: a particle of pump 1 leaves the channel


def _volume_gradient(batch: int, case: str = "V") -> tuple[np.ndarray, float, list]:
    """d(sum over the steps of pump 0's Q)/d(pump 0's drive), pump 0's volume, and the steps
    at which pump 1 failed (batch 2)."""
    pump = BatchPeristalticPump(batch, PeristalticConfig(case=case), backend="torch")
    P = pump.P
    rng = np.random.default_rng(3)
    D0 = torch.tensor(rng.uniform(-1, 1, (STEPS, pump.cfg.n_particles)) * P,
                      requires_grad=True)
    kick = torch.tensor(rng.uniform(-1, 1, pump.cfg.n_particles) * P)
    volume, failed_at = 0.0, []
    for k in range(STEPS):
        rows = [D0[k]]
        if batch == 2:
            rows.append(kick * (BLOW if k >= KICK else 1.0))
        pump.drive_override = torch.stack(rows)
        Q, _, failed, _ = pump.advance(1)
        if batch == 2 and failed[1] >= 0:
            failed_at.append(k)
        volume = volume + Q[0, 0]
    volume.backward()
    return D0.grad.numpy(), float(volume.detach()), failed_at


@pytest.mark.parametrize("case", ["V", "II"])
def test_a_failed_pump_does_not_cut_the_other_pumps_gradient(case):
    g_alone, v_alone, _ = _volume_gradient(1, case)
    g_batch, v_batch, failed_at = _volume_gradient(2, case)
    assert failed_at and failed_at[0] >= KICK  # pump 1 did fail, mid-episode
    assert v_batch == pytest.approx(v_alone, rel=1e-12)
    scale = np.abs(g_alone).max()
    assert scale > 0
    # before the fix, the reset of pump 1 detached every row: pump 0's gradient of the
    # steps before the failure was 0
    assert np.abs(g_batch - g_alone).max() <= 1e-10 * scale

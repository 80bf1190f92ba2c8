"""``GearPump-v1``: two counter-rotating particle pairs in a lobed microchannel."""

from __future__ import annotations

import numpy as np

from .arguments import Range
from .env import START_JITTER, PumpControl, PumpEnv
from .pumps import BatchGearPump, GearConfig, GearPump

# domain randomization is for the peristaltic pump
RANDOMIZE_NONE = Range(none="no randomization, the only value (domain randomization is for "
                            "the peristaltic pump)")


class GearControl(PumpControl):
    """The control loop of B gear pump environments: an action is the spin rate of the upper
    and lower pair in units of omega."""

    def __init__(self, pump: BatchGearPump, control_interval: float | None = None,
                 direction: int = -1, power_cost: float = 0.0,
                 start_jitter: float = START_JITTER, warm_start: bool = False,
                 randomize: dict | None = None) -> None:
        if randomize:
            raise ValueError(f"randomize={randomize!r}: domain randomization is implemented "
                             "for PeristalticPump-v1 and its variants (positions, trap_k, "
                             "force_bound, nu, omega); GearPump-v1 takes randomize=None")
        cfg = pump.cfg
        super().__init__(pump, 2, pump.drag * (cfg.a * cfg.omega) ** 2, control_interval,
                         direction, power_cost, start_jitter, warm_start)

    def with_actions(self, value, act):
        return value.replace(spin=self.pump.sim.backend.asarray(act) * self.omega)

    def reference_positions(self) -> np.ndarray:
        """The lobe centres, one per particle (um)."""
        return np.repeat(self.pump.centres, 2, axis=0)


class GearPumpEnv(PumpEnv):
    """
    ## Description

    The colloidal gear pump: a 19 x 6 x 4 um channel (periodic in x1) with two cylindrical
    lobes of radius 3.5 um bulging out of its side walls at mid-channel; in each lobe a pair of
    touching spheres (radius 1.5 um) spins about the lobe centre, driven by forces in the FCM
    monopole (a stiff spring toward the commanded orbit position plus the Stokes drag of the
    commanded velocity). The baseline counter-rotates the pairs at omega = 2 pi / 4 s, 90
    degrees out of phase, and pumps fluid along the channel.

    ## Action Space

    ``Box(-1, 1, (2,), float32)``: the spin rate of the upper and lower pair in units of omega
    (rad/s), held over the control interval (T/16 by default). The baseline is (+1, -1).
    Out-of-range values are clipped and counted; NaN or infinite values raise ValueError.

    ## Observation Space

    ``Box(-inf, inf, (27,), float32)``: particle offsets from their lobe centres / a (4 x 3),
    particle velocities / (a omega) (4 x 3), sin and cos of omega t, and the last interval's
    mean flux / (a^3 omega).

    ## Rewards

    As ``PeristalticPump-v1``: interval-mean Q/(a^3 omega) in the pumping ``direction``
    (default -1, the baseline's), times interval / T, minus ``power_cost`` times the mean power
    spent in units of 6 pi mu a (a omega)^2.

    ## Starting State

    Fluid at rest; upper pair at angle 0, lower pair at 90 degrees, plus a +-``start_jitter``
    (default 0.02 um) jitter in x2 from ``reset(seed=...)``.

    ## Episode End

    Truncation at ``max_episode_steps`` (64 = 4 periods with ``gym.make``); termination on a
    blow-up or violated constraint with ``info["reason"]`` (a step past the CFL limit is
    sub-stepped instead).

    ## Arguments

    ``gym.make("GearPump-v1", preset="reduced", control_interval=None, direction=-1,
    power_cost=0.0, start_jitter=0.02, render_mode=None, warm_start=False, randomize=None,
    backend="numpy", device=None, dtype="float64", **pump)``; ``randomize`` must be None (no
    domain randomization for the gear); ``pump`` overrides fields of
    ``micropump_env.pumps.GearConfig`` (W3, nu, period, yc, R, phase_offset, ...).
    ``backend="torch"`` (``device`` "cpu" or "cuda", ``dtype`` "float64" or "float32") holds
    the pump's state in torch tensors (``solvers.backend``), as for ``PeristalticPump-v1``.
    """

    def __init__(self, preset: str = "reduced", control_interval: float | None = None,
                 direction: int = -1, power_cost: float = 0.0,
                 start_jitter: float = START_JITTER, render_mode: str | None = None,
                 warm_start: bool = False, randomize: dict | None = None,
                 backend: str = "numpy", device: str | None = None, dtype: str = "float64",
                 **pump) -> None:
        gp = GearPump(GearConfig(preset=preset, **pump), backend=backend, device=device,
                      dtype=dtype)
        control = GearControl(gp.batch, control_interval, direction, power_cost, start_jitter,
                              warm_start, randomize)
        super().__init__(gp, control, render_mode)

    ARGUMENTS = {**PumpEnv.ARGUMENTS, "randomize": RANDOMIZE_NONE}

    @staticmethod
    def action_dim(**kwargs) -> int:
        """Action channels: the spin rate of each of the two pairs."""
        return 2


__all__ = ["RANDOMIZE_NONE", "GearControl", "GearPumpEnv"]

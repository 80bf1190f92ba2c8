"""Physical units of the thermal noise: kT per unit density in the solver's units (um^5/s^2)
and the Peclet number Pe = P a / kT of a peristaltic case, from a temperature, a viscosity and a
density.

The solver's cases run at their own kinematic viscosity nu_s (1 or 1000 um^2/s), not water's
(1e6 um^2/s). In Stokes flow the force that gives a motion scales with the viscosity, so the
case's drive P (calibrated for the amplitude A at nu_s) corresponds in a fluid of kinematic
viscosity nu to the physical force F = rho P nu / nu_s; Pe = F a / (k_B T). The solver's kT that
gives this Pe is P a / Pe. The scaling is exact for the quasi-steady cases (IV, V: omega a^2 / nu
<< 1 in the solver and in water); for cases I-III the solver's flow is inertial while water's is
not, and the figure is the Peclet number of the same drive force only.
"""

from __future__ import annotations

import numpy as np

from .base import check_real
from .peristaltic import PeristalticConfig, PeristalticPump

BOLTZMANN = 1.380649e-23  # J/K
UM = 1e-6  # m


def thermal_energy_per_density(temperature: float, density: float) -> float:
    """k_B T / rho in um^5/s^2 (the solver's kT) for T in K and rho in kg/m^3."""
    check_real("temperature", temperature, "the temperature", 0, strict=True, unit="K")
    check_real("density", density, "the fluid density", 0, strict=True, unit="kg/m^3")
    return float(BOLTZMANN * temperature / density / UM**5)


def thermal_parameters(temperature: float = 300.0, viscosity: float = 1e-3,
                       density: float = 1000.0, case: str = "V", preset: str = "reduced"
                       ) -> dict:
    """kT (solver units) and Pe of peristaltic ``case`` for a fluid at ``temperature`` (K) of
    dynamic ``viscosity`` (Pa s) and ``density`` (kg/m^3): see the module docstring. Also
    the physical drive force (N), k_B T (J), the viscosities and Womersley numbers."""
    check_real("viscosity", viscosity, "the dynamic viscosity", 0, strict=True, unit="Pa s")
    kT_rho = thermal_energy_per_density(temperature, density)
    pump = PeristalticPump(PeristalticConfig(case=case, preset=preset))
    cfg = pump.cfg
    nu_phys = viscosity / density / UM**2  # um^2/s
    force = density * pump.P * UM**4 * nu_phys / cfg.nu  # N
    kBT = BOLTZMANN * temperature
    peclet = force * cfg.a * UM / kBT
    return {"case": case, "preset": preset, "temperature_K": float(temperature),
            "viscosity_Pa_s": float(viscosity), "density_kg_m3": float(density),
            "kBT_J": kBT, "kT_physical_um5_s2": kT_rho, "a_um": cfg.a, "omega": cfg.omega,
            "P": pump.P, "nu_solver": cfg.nu, "nu_physical_um2_s": nu_phys,
            "drive_force_N": force, "peclet": float(peclet),
            "kT": float(pump.P * cfg.a / peclet),
            "womersley_solver": cfg.womersley,
            "womersley_physical": float(cfg.omega * cfg.a**2 / nu_phys),
            "drag_factor": float(pump.P / (6 * np.pi * cfg.nu * cfg.a * cfg.A * cfg.omega))}


__all__ = ["BOLTZMANN", "thermal_energy_per_density", "thermal_parameters"]

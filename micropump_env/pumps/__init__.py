"""The paper's pumps over the generic numerics of ``solvers``: a small base (``BatchPump``: B
pumps of one configuration in lockstep, reset, advance, snapshots; ``Pump``: one pump, its
B = 1 case, with the flux history), the peristaltic pump, the gear pump (each a batch class
and its single view) and the calibration of the peristaltic drive amplitude P."""

from .base import BatchPump, Pump, shared_operators
from .calibration import (
    CalibrationError,
    cache_file,
    calibrate_P,
    calibration_key,
    load_or_calibrate_P,
)
from .gear import GEAR_PRESETS, BatchGearPump, GearConfig, GearPump
from .peristaltic import (
    HOLDS,
    PAPER_TABLE2,
    PERISTALTIC_CASES,
    PRESETS,
    BatchPeristalticPump,
    PeristalticConfig,
    PeristalticPump,
    unknown_case,
)
from .thermal import thermal_energy_per_density, thermal_parameters

__all__ = ["GEAR_PRESETS", "HOLDS", "PAPER_TABLE2", "PERISTALTIC_CASES", "PRESETS",
           "BatchGearPump", "BatchPeristalticPump", "BatchPump", "CalibrationError",
           "GearConfig", "GearPump",
           "PeristalticConfig", "PeristalticPump", "Pump", "cache_file", "calibrate_P",
           "calibration_key", "load_or_calibrate_P", "shared_operators",
           "thermal_energy_per_density", "thermal_parameters", "unknown_case"]

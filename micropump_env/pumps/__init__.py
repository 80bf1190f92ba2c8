"""The paper's pumps over the generic numerics of ``solvers``: a small base (``Pump``: reset,
advance, the flux history, snapshots), the peristaltic pump, the gear pump, the calibration
of the peristaltic drive amplitude P, and B pumps of one configuration in lockstep (``batch``)."""

from .base import Pump, shared_operators
from .batch import BatchGearPump, BatchPeristalticPump, BatchPump
from .calibration import (
    CalibrationError,
    cache_file,
    calibrate_P,
    calibration_key,
    load_or_calibrate_P,
)
from .gear import GEAR_PRESETS, GearConfig, GearPump
from .peristaltic import (
    HOLDS,
    PAPER_TABLE2,
    PERISTALTIC_CASES,
    PRESETS,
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

"""The reference drives shipped with the package: open-loop CMA-ES drives (the ``best.json``
of ``micropump optimize cmaes``) that the leaderboard's normalized score tops out at and that
the task pages' reference returns play (``agents.leaderboard``: ``TASKS``,
``VARIANT_DRIVES``).

Each file here is a byte-for-byte copy of ``results/cmaes/NAME/best.json`` in the repository,
the run folder that found it (with its log and figures): that folder is the record of the
search, this copy is what the code reads, so that scoring works from an installed wheel,
which has no ``results/`` (``tests/test_wheel.py`` checks that the two agree, and that a
wheel installed in a fresh virtual environment scores a run).

    >>> from micropump_env.reference_drives import reference_drive
    >>> reference_drive("wave-K3_caseII_400ev")          # doctest: +SKIP
    '.../micropump_env/reference_drives/wave-K3_caseII_400ev.json'
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

# name -> what the drive is: the K = 3 travelling wave searched on the nominal cases II and V
# (400 evaluations each), the gear's K = 1 Fourier drive (BIPOP, 160 evaluations); the name is
# the run folder's under results/cmaes/
REFERENCE_DRIVES = {
    "wave-K3_caseII_400ev": "K = 3 travelling wave, CMA-ES on PeristalticPump-v0 case II",
    "wave-K3_caseV_400ev": "K = 3 travelling wave, CMA-ES on PeristalticPump-v0 case V",
    "fourier-K1-bipop_gear_160ev": "K = 1 Fourier drive, BIPOP CMA-ES on GearPump-v0",
}
RECORD_FOLDER = "results/cmaes"  # where the run folder of each drive is, in the repository


def _check_name(name: str) -> None:
    if not isinstance(name, str) or name not in REFERENCE_DRIVES:
        raise ValueError(f"reference drive {name!r}: not shipped with the package (the "
                         f"drives are {', '.join(REFERENCE_DRIVES)})")


def reference_drive(name: str) -> str:
    """The path of the shipped reference drive ``name`` (a key of ``REFERENCE_DRIVES``): a
    ``best.json`` that ``agents.cmaes.load_drive`` reads. ValueError naming the shipped
    drives for another name."""
    _check_name(name)
    path = resources.files(__name__).joinpath(f"{name}.json")
    # pip installs a wheel's files on the file system (never zipped), as an editable install
    # and a checkout have them: the drive is a plain file whose path the loaders open
    if not isinstance(path, Path) or not path.is_file():
        raise FileNotFoundError(f"reference drive {name!r}: {path} is not a file (the "
                                "package's data files are missing from this installation)")
    return str(path)


def record_of(name: str) -> str:
    """The repository path of the run folder's ``best.json`` that ``name`` copies (the
    record of the search; not part of an installed package)."""
    _check_name(name)
    return f"{RECORD_FOLDER}/{name}/best.json"


__all__ = ["RECORD_FOLDER", "REFERENCE_DRIVES", "record_of", "reference_drive"]

"""The reference drives shipped with the package: the open-loop CMA-ES drives (the
``best.json`` of ``micropump optimize cmaes``) that the leaderboard's normalized score tops out
at and that the task pages' reference returns play, and the leaderboard's search reference
rows (``agents.leaderboard``: ``TASKS``, ``VARIANT_DRIVES``, ``SEARCH_REFERENCES``): the
drives of the gradient drive search (the ``best.json`` of ``micropump optimize gradient``, the
CMA-ES format) and the free actions of the open-loop optimum (the ``actions.json`` of
``micropump optimize open-loop``).

Each file here is a byte-for-byte copy of the file ``record_of(NAME)`` names in the repository
(``results/cmaes/NAME/best.json``, ``results/gradient/NAME/best.json`` or
``results/open_loop/NAME/actions.json``), in the run folder that found it (with its log and
figures): that folder is the record of the search, this copy is what the code reads, so that
scoring works from an installed wheel, which has no ``results/`` (``tests/test_wheel.py``
checks that the two agree, and that a wheel installed in a fresh virtual environment scores a
run).

    >>> from micropump_env.reference_drives import reference_drive
    >>> reference_drive("wave-K3_caseII_400ev")          # doctest: +SKIP
    '.../micropump_env/reference_drives/wave-K3_caseII_400ev.json'
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

# name -> what the drive is: the K = 3 travelling wave searched by CMA-ES on the nominal cases
# II and V (400 evaluations each), the gear's K = 1 Fourier drive (BIPOP, 160 evaluations), the
# gradient searches' waves and the open-loop optima's actions; the name is its run folder's
REFERENCE_DRIVES = {
    "wave-K3_caseII_400ev": "K = 3 travelling wave, CMA-ES on PeristalticPump-v0 case II",
    "wave-K3_caseV_400ev": "K = 3 travelling wave, CMA-ES on PeristalticPump-v0 case V",
    "fourier-K1-bipop_gear_160ev": "K = 1 Fourier drive, BIPOP CMA-ES on GearPump-v0",
    "wave-K3_caseII_lbfgs": "K = 3 travelling wave, L-BFGS-B gradient search on "
                            "PeristalticPump-v0 case II (40 evaluations)",
    "wave-K3_caseV_lbfgs": "K = 3 travelling wave, L-BFGS-B gradient search on "
                           "PeristalticPump-v0 case V (40 evaluations)",
    "actions-64x6_caseII_lbfgs-from-gradient": "64 x 6 free actions, open-loop optimum of one "
                                               "nominal case-II episode (reset seed 0) from the "
                                               "gradient drive",
    "actions-64x6_caseV_lbfgs-from-cmaes": "64 x 6 free actions, open-loop optimum of one "
                                           "nominal case-V episode (reset seed 0) from the "
                                           "CMA-ES drive",
}
RECORD_FOLDER = "results/cmaes"  # where the run folder of each CMA-ES drive is, in the repository
# the run folder and file of each drive that is not a CMA-ES search's best.json
_RECORDS = {
    "wave-K3_caseII_lbfgs": "results/gradient/wave-K3_caseII_lbfgs/best.json",
    "wave-K3_caseV_lbfgs": "results/gradient/wave-K3_caseV_lbfgs/best.json",
    "actions-64x6_caseII_lbfgs-from-gradient":
        "results/open_loop/actions-64x6_caseII_lbfgs-from-gradient/actions.json",
    "actions-64x6_caseV_lbfgs-from-cmaes":
        "results/open_loop/actions-64x6_caseV_lbfgs-from-cmaes/actions.json",
}


def _check_name(name: str) -> None:
    if not isinstance(name, str) or name not in REFERENCE_DRIVES:
        raise ValueError(f"reference drive {name!r}: not shipped with the package (the "
                         f"drives are {', '.join(REFERENCE_DRIVES)})")


def reference_drive(name: str) -> str:
    """The path of the shipped reference drive ``name`` (a key of ``REFERENCE_DRIVES``): a
    ``best.json`` that ``agents.cmaes.load_drive`` reads, or an open-loop optimum's
    ``actions.json`` (``agents.waveforms.ActionSequence.from_file``). ValueError naming the
    shipped drives for another name."""
    _check_name(name)
    path = resources.files(__name__).joinpath(f"{name}.json")
    # pip installs a wheel's files on the file system (never zipped), as an editable install
    # and a checkout have them: the drive is a plain file whose path the loaders open
    if not isinstance(path, Path) or not path.is_file():
        raise FileNotFoundError(f"reference drive {name!r}: {path} is not a file (the "
                                "package's data files are missing from this installation)")
    return str(path)


def record_of(name: str) -> str:
    """The repository path of the run folder's file (``best.json``, ``actions.json``) that
    ``name`` copies (the record of the search; not part of an installed package)."""
    _check_name(name)
    return _RECORDS.get(name, f"{RECORD_FOLDER}/{name}/best.json")


def name_of_record(path: str) -> str | None:
    """The shipped drive whose record is the repository path ``path`` (as an open-loop
    optimum's ``actions.json`` names its starting drive: ``initial``), or None."""
    return next((n for n in REFERENCE_DRIVES if record_of(n) == path), None)


__all__ = ["RECORD_FOLDER", "REFERENCE_DRIVES", "name_of_record", "record_of",
           "reference_drive"]

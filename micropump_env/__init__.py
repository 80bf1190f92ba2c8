"""micropump-env: Gymnasium environments over the colloidal micro-pump simulations.

The environments (``PeristalticPump-v0``, ``GearPump-v0``) are built on the FCM particle layer,
which is not yet in this release; today the package provides the ``micropump`` console script
(solver validation and meshes, see ``micropump --help``).
"""

__version__ = "0.1.0"

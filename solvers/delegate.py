"""Explicit attribute delegation: the single objects (``NavierStokes``, ``FCMSimulation``,
``Pump``) are the B = 1 case of a batched one they hold, and show a listed set of its
attributes as read-only properties, so that what a single object answers is written where it
is defined (no ``__getattr__``)."""

from __future__ import annotations

__all__ = ["delegate"]


def delegate(owner: str, names: tuple[str, ...]):
    """A class decorator adding, for each of ``names`` the class does not define itself, a
    read-only property returning that attribute of ``getattr(self, owner)``."""

    def add(cls):
        for name in names:
            if name in vars(cls):
                continue
            prop = property(lambda self, n=name: getattr(getattr(self, owner), n),
                            doc=f"``{owner}.{name}``")
            setattr(cls, name, prop)
        cls.DELEGATED = tuple(names)
        return cls

    return add

"""The ``micropump`` console script: a dispatcher over the command table. Each subcommand is
declared once (``contract.Command``: its words, options, library call, run folder, resume,
output files, length limits) in the module of its family:

- ``studies``: ``validate``, ``mesh``, ``pump``, ``thermal``, ``reproduce``, ``sweep``;
- ``search``: ``optimize cmaes|gradient|open-loop``;
- ``learn``: ``train ppo|sac|apg``, ``evaluate``, ``leaderboard``;

and ``contract`` gives every one of them the same guarantees (checks before the work, run
folders, resume, strict ``--json``, signals, exit codes: docs/reliability.md). Every command
has ``--help``. Imported by nothing; the agents are imported only inside the commands that
use them."""

from __future__ import annotations

import argparse

from . import learn, search, studies
from .contract import Command, leaf_parsers, run
from .options import backend_context

__all__ = ["COMMANDS", "GROUPS", "build_parser", "commands", "main"]

COMMANDS: tuple[Command, ...] = (*studies.COMMANDS, *search.COMMANDS, *learn.COMMANDS)
GROUPS = {**studies.GROUPS, **search.GROUPS, **learn.GROUPS}
DESCRIPTION = ("Colloidal micro-pump simulation: solver validation, meshes, pumps, reproduction "
               "of the paper's studies, drive optimization and RL.")


def build_parser(select: list[str] | tuple | None = ()) -> argparse.ArgumentParser:
    """The parser of every registered command (``COMMANDS``); ``select``: the words of a
    command line (a lazy command's options only when they name it; None: every command's
    options, as ``commands`` enumerates them)."""
    from .contract import build_parser as build

    return build(COMMANDS, GROUPS, DESCRIPTION, select=select)


def commands() -> dict:
    """The registered subcommands: their words -> ``contract.Leaf`` (declaration, parser,
    options), read from the parser."""
    return leaf_parsers(build_parser(select=None))


def main(argv: list[str] | None = None) -> int:
    """Run the command of ``argv`` (None: ``sys.argv``, the console script) under the
    contract (``contract.run``); returns the exit status: 0, 2 for a refusal, 130 after
    Ctrl-C, 143 after SIGTERM."""
    return run(build_parser, argv, context=backend_context)

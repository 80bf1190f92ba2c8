"""The command layer: every ``micropump`` subcommand is a ``Command`` declared once (its words,
its options, the library call, its run folder, how it resumes, its output files, its length
limits), and this module gives every one of them the same guarantees, so that no command
re-implements them:

- options checked before any work: a seed that numpy takes, ``--env-kwargs`` names the
  environment knows, lengths within their limits, output files that can be written;
- the run folder (``RunFolder``): a new, empty or own folder (``solvers.io.run_folder``: the
  marker, the lock, refusal of a user's or a foreign folder, nothing left behind by a refused
  start), checked before the work; held around the library call when the library does not
  hold it itself;
- ``--resume``: options given with it must agree with the ones the run recorded, or are
  refused by name;
- ``--json``: strict JSON on stdout (``null``, never ``NaN``), everything else on stderr;
- SIGINT and SIGTERM: the command saves what it has and exits 130 / 143;
- refusals: the library's ``ValueError``/``KeyError``/``OSError`` as one line and exit 2, its
  parameter names as the flags of the command (``flag_message``; the table of names is read
  from the parsers, not written by hand).

``tests/test_contract.py`` walks the registered commands from the parser and runs the same
battery on each (docs/reliability.md has the table)."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import os
import re
import sys
from collections.abc import Callable, Iterator, Sequence

__all__ = ["Command", "CommandParser", "INTERRUPT_GRACE_SECONDS", "LazyChoices", "Leaf", "Length",
           "RunFolder", "STOP_SIGNALS", "StopSignals", "UsageError", "build_parser",
           "flag_message", "given_options", "leaf_parsers", "one_line", "os_error",
           "parameter_flags", "print_json", "run", "strict_json"]

INTERRUPT_GRACE_SECONDS = 2.0  # a repeated SIGINT/SIGTERM this soon after the first: ignored
STOP_SIGNALS = ("SIGINT", "SIGTERM")  # both stop a command as Ctrl-C does


class LazyChoices(Sequence):
    """The choices of an option, read from the library only when argparse checks a value or
    prints ``--help``: the parser names the library's own tuple (``agents.cmaes.RESTART_MODES``)
    instead of a copy, and building the parser imports no agent."""

    def __init__(self, module: str, name: str, before: tuple = ()) -> None:
        self.module, self.name, self.before = module, name, tuple(before)

    def _values(self) -> tuple:
        import importlib

        return (*self.before, *getattr(importlib.import_module(self.module), self.name))

    def __getitem__(self, i):
        return self._values()[i]

    def __len__(self) -> int:
        return len(self._values())

    def __contains__(self, value) -> bool:
        return value in self._values()

    def __repr__(self) -> str:
        return repr(self._values())


@dataclasses.dataclass(frozen=True)
class RunFolder:
    """A command's run folder.

    kind: the run marker's kind (``solvers.io.RUN_MARKER``): ``cmaes``, ``sb3``, ``gradient``...
    option: the option that names the folder (its ``dest``; ``out``).
    resume: the option that continues a run (a flag on ``option``, or a folder of its own), or
        None when the command does not resume.
    resume_is_folder: ``resume`` names the folder itself (``train --resume DIR``).
    held_by_library: the library call marks and checks the folder itself
        (``solvers.io.run_folder`` inside it, sharing the layer's lock); otherwise the layer
        marks it too. The layer locks every run folder around the call.
    manifest: the names the run writes (held by the layer: its marker lists them).
    what, hint: the words of the refusal of a second run into the folder.
    kinds: more marker kinds the folder may carry (``train``: ``sb3`` or ``rllib``).
    recorded: the run's options, read from its folder (``dest -> value``), for the check of
        options given with ``resume``; None: nothing recorded to compare.
    resume_takes: options that may change on a resume (the new total of ``steps``...).
    adopt: recognizes an unmarked folder that an earlier version of this kind of run wrote
        (the library marks it), where a user's folder is refused.
    """

    kind: str
    option: str = "out"
    resume: str | None = None
    resume_is_folder: bool = False
    held_by_library: bool = True
    manifest: tuple[str, ...] = ()
    what: str = "run"
    hint: str = "choose another --out"
    kinds: tuple[str, ...] = ()
    recorded: Callable[[str], dict] | None = None
    resume_takes: frozenset = frozenset()
    adopt: Callable[[str], bool] | None = None


@dataclasses.dataclass(frozen=True)
class Length:
    """The largest value of an option whose run grows with it, and why (the estimate the
    refusal prints)."""

    maximum: int
    why: str


@dataclasses.dataclass(frozen=True)
class Command:
    """One subcommand, declared once.

    words: its words after ``micropump`` (``("optimize", "open-loop")``).
    help: one line for the parent's ``--help``.
    arguments: adds its options to its parser.
    call: runs it on the parsed arguments; returns the exit status.
    folder: its run folder, or None (the command writes no folder).
    files: the options that name an output file (checked before the work).
    lengths: per option, its largest value (``Length``).
    env: the option naming the environment id whose parameters ``--env-kwargs`` may name
        (``env``), or a fixed id; None: no environment arguments.
    description: the text of its own ``--help`` (default: ``help``).
    fixed: values its words imply (``train sac``: ``algo`` sac), compared like options with
        what a resumed run recorded.
    lazy: its options come from the library (``agents.apg.add_arguments``): added only when
        the command runs or the table is enumerated, so that the parser of another command
        imports no agent.
    parameters: the library's names of options it passes under another name (``start``:
        ``x0``), for the flags in refusals.
    """

    words: tuple[str, ...]
    help: str
    arguments: Callable[[argparse.ArgumentParser], None]
    call: Callable[[argparse.Namespace], int]
    folder: RunFolder | None = None
    files: tuple[str, ...] = ()
    lengths: dict = dataclasses.field(default_factory=dict)
    env: str | None = None
    description: str | None = None
    fixed: dict = dataclasses.field(default_factory=dict)
    lazy: bool = False
    parameters: dict = dataclasses.field(default_factory=dict)

    @property
    def name(self) -> str:
        return " ".join(self.words)


# -- the parser ---------------------------------------------------------------------------------
_COMMAND_KEY = "micropump_command"  # the namespace attribute that carries the Command


class UsageError(ValueError):
    """A command line the parser cannot read (an unknown option, a value of the wrong type):
    a refusal like any other, one line and exit 2."""


class CommandParser(argparse.ArgumentParser):
    """argparse's parser whose errors are ``UsageError`` (one line, exit 2, through the
    layer) instead of a usage block and ``SystemExit``; ``--help`` still prints and exits."""

    def error(self, message: str):
        raise UsageError(f"{message} (see {self.prog} --help)")


class _Recorder:
    """A parser (or an argument group of one) that notes every option added to it, so that
    the layer knows each command's options without reading argparse's internals."""

    def __init__(self, parser, actions: list) -> None:
        self._parser, self._actions = parser, actions

    def add_argument(self, *names, **kw) -> argparse.Action:
        if isinstance(kw.get("choices"), LazyChoices) and "metavar" not in kw:
            # argparse reads the choices for a default metavar when the option is added
            kw["metavar"] = names[-1].lstrip("-").upper().replace("-", "_")
            kw["help"] = (kw.get("help") or "") + " (one of %(choices)s)"
        action = self._parser.add_argument(*names, **kw)
        self._actions.append(action)
        return action

    def add_mutually_exclusive_group(self, **kw) -> _Recorder:
        return _Recorder(self._parser.add_mutually_exclusive_group(**kw), self._actions)

    def add_argument_group(self, *a, **kw) -> _Recorder:
        return _Recorder(self._parser.add_argument_group(*a, **kw), self._actions)

    def __getattr__(self, name: str):
        return getattr(self._parser, name)


@dataclasses.dataclass(frozen=True)
class Leaf:
    """A registered subcommand: its declaration, its parser and the options it takes."""

    command: Command
    parser: argparse.ArgumentParser
    options: tuple[argparse.Action, ...]


def build_parser(commands: Sequence[Command], groups: dict[tuple[str, ...], str],
                 description: str, select: Sequence[str] | None = None
                 ) -> argparse.ArgumentParser:
    """The ``micropump`` parser of ``commands``: a subparser per word (``groups``: the help of
    the intermediate words, ``("optimize",)``), abbreviations of options off (so that the
    options given are read from the words exactly: ``given_options``). The commands are
    listed on the parser as ``micropump_leaves`` (words -> ``Leaf``). ``select``: the words
    of a command line; a ``lazy`` command gets its options only when they select it (None:
    every command gets them)."""
    root = CommandParser(prog="micropump", description=description, allow_abbrev=False)
    subs: dict[tuple[str, ...], object] = {}
    parsers: dict[tuple[str, ...], argparse.ArgumentParser] = {(): root}

    def child(words: tuple[str, ...], **kw) -> argparse.ArgumentParser:
        prefix = words[:-1]
        if prefix not in subs:
            dest = "_".join(("command", *prefix))
            subs[prefix] = parsers[prefix].add_subparsers(dest=dest, required=True)
        return subs[prefix].add_parser(words[-1], allow_abbrev=False, **kw)

    leaves: dict[tuple[str, ...], Leaf] = {}
    for cmd in commands:
        for depth in range(1, len(cmd.words)):
            prefix = cmd.words[:depth]
            if prefix not in parsers:
                parsers[prefix] = child(prefix, help=groups.get(prefix),
                                        description=groups.get(prefix))
        p = child(cmd.words, help=cmd.help, description=cmd.description or cmd.help)
        actions: list[argparse.Action] = []
        if not cmd.lazy or select is None or tuple(select[:len(cmd.words)]) == cmd.words:
            cmd.arguments(_Recorder(p, actions))
        p.set_defaults(**cmd.fixed, **{_COMMAND_KEY: cmd})
        parsers[cmd.words] = p
        leaves[cmd.words] = Leaf(cmd, p, tuple(actions))
    root.micropump_leaves = leaves
    return root


def leaf_parsers(parser: argparse.ArgumentParser) -> dict[tuple[str, ...], Leaf]:
    """Every registered subcommand of a parser of ``build_parser`` (what the contract test
    enumerates: a command in the table is covered without a new test)."""
    return parser.micropump_leaves


def parameter_flags(parser: argparse.ArgumentParser,
                    words: tuple[str, ...] | None = None) -> dict[str, str]:
    """Each option's ``dest`` (and each library name of ``Command.parameters``) -> its long
    flag (``n_envs`` -> ``--n-envs``, ``start`` -> ``--x0``): the names the library's
    messages use for the parameters it was given, read from the parsers; of the command of
    ``words``, or (None) of every command."""
    flags: dict[str, str] = {}
    for w, leaf in leaf_parsers(parser).items():
        if words is not None and w != words:
            continue
        own = {a.dest: max(a.option_strings, key=len) for a in leaf.options if a.option_strings}
        for name, dest in leaf.command.parameters.items():
            if dest in own:
                own[name] = own[dest]
        for k, v in own.items():
            flags.setdefault(k, v)
    return flags


def given_options(leaf: Leaf, argv: Sequence[str]) -> set[str]:
    """The ``dest`` of every option of ``leaf`` that ``argv`` gives explicitly (abbreviations
    are off, so a flag is its exact word or ``--flag=value``): what ``--resume`` compares
    with the run's recorded options, where a value left at its default is not a request."""
    return {a.dest for a in leaf.options if any(
        w == s or w.startswith(s + "=") for w in argv for s in a.option_strings)}


# -- output -------------------------------------------------------------------------------------
def strict_json(obj):
    """``obj`` with every non-finite float as None and numpy scalars and arrays as Python
    values: what ``json.dumps(..., allow_nan=False)`` takes (JSON has no NaN)."""
    if isinstance(obj, dict):
        return {str(k): strict_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [strict_json(v) for v in obj]
    if isinstance(obj, bool) or obj is None or isinstance(obj, (str, int)):
        return obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if hasattr(obj, "tolist"):  # numpy scalars and arrays, torch tensors
        return strict_json(obj.tolist())
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    try:
        return strict_json(float(obj))
    except (TypeError, ValueError):
        return str(obj)


_json_stdout = None  # the real stdout while a --json command runs with its other output on stderr


def print_json(obj, indent: int | None = 2) -> None:
    """Print a command's result as strict JSON (``strict_json``) on the real stdout (a
    ``--json`` command's other printing goes to stderr)."""
    print(json.dumps(strict_json(obj), indent=indent, allow_nan=False),
          file=_json_stdout or sys.stdout, flush=True)


def one_line(msg: str) -> str:
    return " ".join(line.strip() for line in msg.splitlines() if line.strip())


def os_error(exc: OSError) -> str:
    """One line for a failed file operation, naming the path."""
    if exc.filename is not None and exc.strerror:
        where = exc.filename if exc.filename2 is None else f"{exc.filename} -> {exc.filename2}"
        return f"{where}: {exc.strerror}"
    return str(exc) or type(exc).__name__


def flag_message(msg: str, flags: dict[str, str]) -> str:
    """A library message with its parameter mentions as the command's flags (``flags``:
    ``parameter_flags``): ``name=value`` becomes ``--flag value``, a bare ``name=`` (advice:
    ``continue it with resume=``) ``--flag``, and a leading ``name:`` ``--flag:``. Only names
    at the start of the message or after white space are read as mentions."""
    names = "|".join(sorted(map(re.escape, flags), key=len, reverse=True))
    if not names:
        return msg

    def one(m: re.Match) -> str:
        after = m.group(2)
        gap = " " if after and not after.isspace() and after not in ",;:.)" else ""
        return flags[m.group(1)] + gap + after

    msg = re.sub(rf"^({names}):(?=\s)", lambda m: flags[m.group(1)] + ":", msg)
    return re.sub(rf"(?<!\S)({names})=(.?)", one, msg)


# -- signals ------------------------------------------------------------------------------------
class StopSignals:
    """The handlers of SIGINT and SIGTERM while a command runs. The first of either raises
    KeyboardInterrupt (the command saves what it has, as on Ctrl-C) and is recorded
    (``signum``: the exit status is 128 + it, 130 or 143); repeats within
    ``INTERRUPT_GRACE_SECONDS`` of it, or once the line is printed (``quiet``), are ignored,
    so that the first one's clean-up runs to its end; a later one interrupts the clean-up as
    well. A signal ignored at the start (nohup, a background job) stays ignored; outside the
    main thread nothing is installed."""

    def __init__(self) -> None:
        self.signum: int | None = None
        self.first_at = 0.0
        self.quiet = False
        self._saved: dict = {}

    def install(self) -> None:
        import signal
        import threading

        if threading.current_thread() is not threading.main_thread():
            return
        for name in STOP_SIGNALS:
            sig = getattr(signal, name, None)
            if sig is None or signal.getsignal(sig) is signal.SIG_IGN:
                continue
            self._saved[sig] = signal.signal(sig, self._handle)

    def _handle(self, signum: int, frame) -> None:
        import time

        now = time.monotonic()
        if self.signum is None:
            self.signum, self.first_at = signum, now
            raise KeyboardInterrupt
        if self.quiet or now - self.first_at < INTERRUPT_GRACE_SECONDS:
            return
        raise KeyboardInterrupt

    def status(self) -> int:
        """128 + the signal; 130 for a Ctrl-C that came as a KeyboardInterrupt alone."""
        import signal

        return 128 + self.signum if self.signum is not None else 128 + signal.SIGINT

    def restore(self, keep_ignoring: bool = False) -> None:
        """The handlers from before ``install``; with ``keep_ignoring``, SIG_IGN instead (the
        process is about to exit: a late Ctrl-C would print a traceback from the
        interpreter's shut-down)."""
        import signal

        for sig, prev in self._saved.items():
            signal.signal(sig, signal.SIG_IGN if keep_ignoring
                          else signal.SIG_DFL if prev is None else prev)
        self._saved = {}


# -- the checks before the work -----------------------------------------------------------------
def _check_common(cmd: Command, args: argparse.Namespace, given: set[str],
                  flags: dict[str, str]) -> None:
    """What every command checks before any work: the seed, the environment arguments, the
    lengths, the output files, the run folder and the options of a resume."""
    if getattr(args, "seed", None) is not None:
        from agents.evaluators import check_seed

        check_seed(args.seed)
    env_kwargs = getattr(args, "env_kwargs", None)
    if cmd.env is not None and env_kwargs is not None:
        from agents.evaluators import check_env_id, check_env_kwargs

        env_id = getattr(args, cmd.env, None) or cmd.env
        check_env_id(env_id)
        check_env_kwargs(env_id, env_kwargs)
    for dest, length in cmd.lengths.items():
        value = getattr(args, dest, None)
        if isinstance(value, int) and value > length.maximum:
            raise ValueError(f"{dest}={value}: at most {length.maximum:,} ({length.why})")
    from solvers.io import check_output_file

    for dest in cmd.files:
        if getattr(args, dest, None) is not None:
            check_output_file(getattr(args, dest), dest)
    if cmd.folder is not None:
        _check_folder(cmd, args, given, flags)


def _resuming(spec: RunFolder, args: argparse.Namespace) -> bool:
    return spec.resume is not None and bool(getattr(args, spec.resume, None))


def folder_of(spec: RunFolder, args: argparse.Namespace) -> str:
    """The folder a command of ``spec`` writes: ``--resume DIR`` when it names one, else
    ``--out``."""
    if spec.resume_is_folder and _resuming(spec, args):
        return getattr(args, spec.resume)
    return getattr(args, spec.option)


def _check_folder(cmd: Command, args: argparse.Namespace, given: set[str],
                  flags: dict[str, str]) -> None:
    """The run folder refused before any work when no run could write it: an empty name, a
    file, a symbolic link, a user's folder with files, a run of another kind; a resume needs
    a run folder of this kind, and the options given with it (and the values the command's
    words imply) must be the run's."""
    from solvers.io import LOCK_NAME, RUN_MARKER, read_run_marker

    spec = cmd.folder
    resume = _resuming(spec, args)
    option = spec.resume if resume and spec.resume_is_folder else spec.option
    path = folder_of(spec, args)
    flag = flags.get(option, option)
    if not isinstance(path, str) or not path:
        raise ValueError(f"{option}={path!r}: empty (give a folder name)")
    if os.path.islink(path):
        raise ValueError(f"{option}={path}: a symbolic link (give the folder itself)")
    if os.path.lexists(path) and not os.path.isdir(path):
        raise ValueError(f"{option}={path}: exists and is not a folder")
    kinds = (spec.kind, *spec.kinds)
    mark = read_run_marker(path) if os.path.isdir(path) else None
    if mark is not None and mark["kind"] not in kinds:
        raise ValueError(f"{option}={path}: holds a micropump {mark['kind']} run, not a "
                         f"{' or '.join(kinds)} one: choose another {flag}")
    if not resume:
        held = ([n for n in os.listdir(path) if n not in (LOCK_NAME, RUN_MARKER)]
                if os.path.isdir(path) and mark is None
                and not (spec.adopt is not None and spec.adopt(path)) else [])
        if held:
            shown = ", ".join(sorted(held)[:8]) + (", ..." if len(held) > 8 else "")
            raise ValueError(f"{option}={path}: holds files that no micropump {spec.kind} run "
                             f"wrote ({shown}); a run writes only into a new or empty folder or "
                             f"its own run folder: choose another {flag}")
        return
    if mark is None:
        raise ValueError(f"{option}={path}: not a run folder of micropump (no "
                         f"{'marker' if os.path.isdir(path) else 'such folder'}): "
                         f"{flags.get(spec.resume, spec.resume)} continues only a folder a run "
                         "marked as its own")
    if spec.recorded is None:
        return
    recorded = spec.recorded(path)
    again = flags.get(spec.resume, spec.resume)
    for dest, mine in sorted(cmd.fixed.items()):
        if dest in recorded and recorded[dest] != mine:
            raise ValueError(f"micropump {cmd.name} and {again}: the run in {path} is "
                             f"{dest} {_shown(recorded[dest])}: give its command")
    skip = {spec.resume, "json"} | (set() if spec.resume_is_folder else {spec.option})
    for dest in sorted(given - spec.resume_takes - skip):
        mine, name = getattr(args, dest), flags.get(dest, dest)
        if dest not in recorded:
            raise ValueError(f"{name} and {again}: a resumed run keeps the options of its "
                             f"run in {path}; leave {name} out")
        if not _agrees(mine, recorded[dest]):
            raise ValueError(f"{name} {_shown(mine)} and {again}: the run in {path} has "
                             f"{_shown(recorded[dest])}; leave {name} out or give the run's "
                             "value")


def _agrees(given, recorded) -> bool:
    """A given option that asks for what the run has: equal, or (an object such as
    ``--env-kwargs``) every name it gives with the run's value."""
    if isinstance(given, dict) and isinstance(recorded, dict):
        return all(k in recorded and recorded[k] == v for k, v in given.items())
    return given == recorded


def _shown(v) -> str:
    return json.dumps(v) if isinstance(v, (dict, list)) else str(v)


@contextlib.contextmanager
def _held_folder(cmd: Command, args: argparse.Namespace) -> Iterator[None]:
    """The run folder of a command, locked by the layer around the library call
    (``solvers.io.exclusive_folder``: a second run into it is refused here, and a folder the
    call created and left empty is removed); a library that marks and checks the folder
    itself (``run_folder`` inside it) shares the lock, the others' folder is marked here."""
    spec = cmd.folder
    if spec is None:
        yield
        return
    from solvers.io import exclusive_folder, run_folder

    path = folder_of(spec, args)
    with exclusive_folder(path):
        if spec.held_by_library:
            yield
            return
        with run_folder(path, spec.kind, spec.manifest, new=not _resuming(spec, args),
                        what=spec.what, hint=spec.hint.replace("--out", "out=")):
            yield


def _interrupted(cmd: Command | None, args: argparse.Namespace) -> str:
    """What an interrupted command leaves, in one line."""
    spec = cmd.folder if cmd is not None else None
    out = folder_of(spec, args) if spec is not None else getattr(args, "out", None)
    if isinstance(out, str) and out and os.path.isdir(out) and any(
            not n.startswith(".") for n in os.listdir(out)):
        more = ("" if spec is None or not spec.resume else f" (continue with --resume {out})"
                if spec.resume_is_folder else " (continue with --resume and the same arguments)")
        return f"micropump: interrupted; partial results in {out}{more}"
    return "micropump: interrupted; no results written"


# -- running a command --------------------------------------------------------------------------
def run(parser: argparse.ArgumentParser | Callable[[list[str]], argparse.ArgumentParser],
        argv: Sequence[str] | None,
        context: Callable[[argparse.Namespace, str], str] | None = None) -> int:
    """Parse ``argv`` (None: ``sys.argv``) with ``parser`` (or the parser that
    ``parser(words)`` builds for them) and run its command under the
    contract; returns the exit status: 0; 2 for a refusal (one line on stderr: the library's
    parameter names as flags); 130 after Ctrl-C and 143 after SIGTERM (what the command
    finished is saved, and the line says where). With ``--json``, stdout holds the JSON object
    only. After an interruption of the console script (``argv`` None) SIGINT and SIGTERM stay
    ignored until the process exits; a call with a list gets its old handlers back.
    ``context``: a last touch of a refusal's line (``--backend torch: ...``)."""
    from solvers.io import is_interrupt

    global _json_stdout
    words = sys.argv[1:] if argv is None else list(argv)
    parser = parser(words) if callable(parser) else parser
    try:
        args = parser.parse_args(words)
    except UsageError as exc:
        print(one_line(f"micropump: error: {exc}"), file=sys.stderr)
        return 2
    cmd: Command | None = getattr(args, _COMMAND_KEY, None)
    flags = parameter_flags(parser, cmd.words if cmd is not None else None)
    stop, saved_json, interrupted = StopSignals(), _json_stdout, False
    stop.install()
    try:
        with contextlib.ExitStack() as quiet_stdout:
            if getattr(args, "json", False):
                _json_stdout = sys.stdout
                quiet_stdout.enter_context(contextlib.redirect_stdout(sys.stderr))
            try:
                if cmd is not None:
                    leaf = leaf_parsers(parser)[cmd.words]
                    _check_common(cmd, args, given_options(leaf, words), flags)
                with _held_folder(cmd, args) if cmd is not None else contextlib.nullcontext():
                    return int(cmd.call(args) or 0)
            except SystemError as exc:  # Ctrl-C inside a numba kernel: a SystemError
                if is_interrupt(exc):
                    raise KeyboardInterrupt from exc
                raise
    except KeyboardInterrupt:
        stop.quiet = interrupted = True
        print(f"\n{_interrupted(cmd, args)}", file=sys.stderr)
        return stop.status()
    except (ValueError, KeyError) as exc:
        msg = flag_message(str(exc), flags)
        if context is not None:
            msg = context(args, msg)
        print(one_line(f"micropump: error: {msg}"), file=sys.stderr)
        return 2
    except OSError as exc:  # a result in the way, an output folder below a file, read-only...
        print(one_line(f"micropump: error: {flag_message(os_error(exc), flags)}"),
              file=sys.stderr)
        return 2
    finally:
        _json_stdout = saved_json
        stop.restore(keep_ignoring=interrupted and argv is None)

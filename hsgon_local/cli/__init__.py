"""The ``hsgon`` command line: one module per subcommand group, each with ``register(subparsers)``.

Exit codes: 0 done, 1 the run failed (a model that answered nothing, a disk that filled, a bug in
our code), 2 bad input (the message names the option, file or field and the fix), 130 interrupted
(Ctrl-C or SIGTERM; results written so far are whole and ``--resume`` continues them). A bug shows
a one-line summary; ``--debug`` (or ``HSGON_DEBUG=1``) shows its traceback.

May import: types, mapping, graph, perception, ranking, agent, config, models, models.tools, adapters, world, envs,
evaluation, robot, bench.

Nothing imports it but ``python -m hsgon_local``.
"""

from __future__ import annotations

import argparse
import errno
import importlib
import os
import re
import signal
import sys
import traceback
from collections.abc import Sequence

from hsgon_local.types.errors import UserError
from hsgon_local.types.interfaces import BackendError

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT, EXIT_INTERRUPTED = 0, 1, 2, 130
MAX_ECHO = 300  # characters of a user's value echoed back in a message

# Subcommand modules, imported lazily so `hsgon scenes` never loads a model library.
SUBCOMMAND_MODULES = ("scenes", "episode", "benchmark", "models", "config", "bench", "serve", "perceive")

__all__ = ["UserError", "main", "build_parser"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="hsgon", description="HSG-ON object navigation, offline first.")
    parser.add_argument("--debug", action="store_true", help="show tracebacks of internal errors")
    parser.add_argument("--version", action=_VersionAction, help="show hsgon's, Python's and the key packages' versions")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in SUBCOMMAND_MODULES:
        importlib.import_module(f"hsgon_local.cli.{name}").register(subparsers)
    return parser


class _VersionAction(argparse.Action):
    def __init__(self, option_strings: Sequence[str], dest: str, **kwargs: object) -> None:
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS, help=kwargs.get("help"))

    def __call__(self, parser: argparse.ArgumentParser, *args: object) -> None:
        from hsgon_local.cli.versions import version_report

        try:
            print(version_report(), flush=True)
        except BrokenPipeError:  # hsgon --version | head -1
            _quiet_stdout()
        parser.exit()


def _terminate(signum: int, frame: object) -> None:
    raise KeyboardInterrupt  # SIGTERM ends a run like Ctrl-C: whole lines, resumable, one message


_NEGATIVE_VALUE = re.compile(r"^-\d[\d.,eE+-]*$")


def join_negative_values(argv: list[str]) -> list[str]:
    """``--pose -1,1`` becomes ``--pose=-1,1``: argparse would read ``-1,1`` as an unknown option."""
    out: list[str] = []
    for arg in argv:
        if out and _NEGATIVE_VALUE.match(arg) and out[-1].startswith("--") and "=" not in out[-1]:
            out[-1] = f"{out[-1]}={arg}"
        else:
            out.append(arg)
    return out


def main(argv: Sequence[str] | None = None) -> int:
    argv = join_negative_values(list(sys.argv[1:] if argv is None else argv))
    debug = "--debug" in argv or os.environ.get("HSGON_DEBUG", "") not in ("", "0")
    parser = build_parser()
    args = parser.parse_args(argv)
    previous = signal.signal(signal.SIGTERM, _terminate) if _main_thread() else None
    try:
        return int(args.handler(args) or 0)
    except KeyboardInterrupt:
        resumable = getattr(args, "benchmark_command", None) == "run"
        tail = "; results written so far are whole (continue with --resume)" if resumable else ""
        print(f"hsgon: interrupted{tail}", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        _quiet_stdout()
        return EXIT_OK
    except user_errors() as exc:
        print(f"hsgon: error: {cut(str(exc))}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except BackendError as exc:
        print(f"hsgon: backend error: {cut(str(exc))}", file=sys.stderr)
        return EXIT_BAD_INPUT if exc.fatal else EXIT_FAILED
    except Exception as exc:  # noqa: BLE001 - everything else is a bug or a failed run: exit 1
        return _failed(exc, debug)
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def _failed(exc: Exception, debug: bool) -> int:
    from hsgon_local.bench.benchmark import RayStartError, ResultsWriteError
    from hsgon_local.evaluation.runs import ModelRankerFailure

    if isinstance(exc, (ModelRankerFailure, ResultsWriteError, RayStartError)):
        print(f"hsgon: failed: {cut(str(exc))}", file=sys.stderr)
        return EXIT_FAILED
    if isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG):
        why = {errno.ENOSPC: "the disk is full", errno.EDQUOT: "the disk quota is used up",
               errno.EFBIG: "a file grew past the size limit (ulimit -f)"}[exc.errno]
        print(f"hsgon: failed: {why} ({exc.filename or 'output'}); files it was replacing are unchanged: free space "
              "and run again", file=sys.stderr)
        return EXIT_FAILED
    if isinstance(exc, OSError) and exc.filename and exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        # the machine refused a path the user gave or set (a read-only folder, a file's permissions): theirs to fix
        print(f"hsgon: error: {cut(str(exc.filename))}: {exc.strerror or exc}; check the path, its permissions and "
              "whether its file system is read-only", file=sys.stderr)
        return EXIT_BAD_INPUT
    if debug:
        traceback.print_exc()
    summary = f"{type(exc).__name__}: {cut(str(exc))}" if str(exc) else type(exc).__name__
    print(f"hsgon: internal error ({summary}); this is a bug. Run with --debug (or HSGON_DEBUG=1) for the "
          "traceback and report it with the versions `hsgon --version` prints", file=sys.stderr)
    return EXIT_FAILED


def cut(text: str, limit: int = MAX_ECHO * 3) -> str:
    """A message cut to a readable length (a 100,000-character target name is not echoed whole)."""
    text = " ".join(text.split("\n")) if "\n" in text else text
    return text if len(text) <= limit else text[:limit] + f"... ({len(text) - limit} more characters)"


def _main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()


def _quiet_stdout() -> None:
    """A closed pipe (``hsgon ... | head``): stop quietly, without a second error at exit."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):
        pass


def user_errors() -> tuple[type[BaseException], ...]:
    """Errors that mean bad input: one line, no traceback. Anything else is a failure (exit 1)."""
    from hsgon_local.mapping.grid import UnreachableGoalError
    from hsgon_local.models.registry import ModelError

    return (UserError, UnreachableGoalError, ModelError)

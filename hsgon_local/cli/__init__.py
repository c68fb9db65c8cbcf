"""The ``hsgon`` command line: one module per subcommand group, each with ``register(subparsers)``.

Exit codes: 0 done, 1 the run itself failed (a verify mismatch), 2 bad input (unknown
scene, malformed file, missing model), 130 interrupted.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from hsgon_local.interfaces import BackendError

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT, EXIT_INTERRUPTED = 0, 1, 2, 130

# Subcommand modules, imported lazily so `hsgon scenes` never loads a model library.
SUBCOMMAND_MODULES = ("scenes", "episode", "benchmark", "models")


class UserError(Exception):
    """Bad input from the user: printed as one line, exit code 2."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="hsgon", description="HSG-ON object navigation, offline first.")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in SUBCOMMAND_MODULES:
        importlib.import_module(f"hsgon_local.cli.{name}").register(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.handler(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except user_errors() as exc:
        print(f"hsgon: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except BackendError as exc:
        print(f"hsgon: backend error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT if exc.fatal else EXIT_FAILED


def user_errors() -> tuple[type[BaseException], ...]:
    """Errors that mean bad input (a file, a name, a missing model or package): one line, no traceback.
    Anything else is a bug and keeps its traceback."""
    from hsgon_local.benchmark import ResultsFileError
    from hsgon_local.episodes import EpisodeFileError
    from hsgon_local.evaluation import EpisodeError
    from hsgon_local.planner import UnreachableGoalError
    from hsgon_local.registry import ModelError
    from hsgon_local.scenes import SceneError

    return (UserError, SceneError, EpisodeError, EpisodeFileError, ResultsFileError, UnreachableGoalError, ModelError,
            LookupError, FileNotFoundError, ImportError)

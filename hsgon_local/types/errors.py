"""The error families every entry point shares.

``HsgonInputError`` is what the user must fix (a bad option, file, field or name, a missing model or
key); each input surface has its subclass (``ConfigError``, ``ResultsFileError``, ``SceneFileError``,
``RobotInputError``, ``UserFileError``, ...). The CLI prints it as one line and exits 2; ``hsgon serve``
answers 400/422. ``UserError`` is the same class under its older name. Anything else that escapes is a
bug in our code: exit 1, a short message, and the traceback behind ``--debug`` (or ``HSGON_DEBUG=1``).
"""

from __future__ import annotations

import importlib
from types import ModuleType


class HsgonInputError(Exception):
    """Bad input the user can fix; the message names the thing (option, file, field) and the fix."""


UserError = HsgonInputError  # the older name; the same class


class MissingDependencyError(UserError, ImportError):
    """An optional package is not installed; the message names the extra that brings it."""


def import_extra(module: str, extra: str, what: str = "", package: str | None = None) -> ModuleType:
    """``import module``, a heavy dependency, or the one-line ``missing_extra`` error naming the extra that brings it
    (``package``: its name on PyPI where that is not the module's)."""
    try:
        return importlib.import_module(module)
    except ImportError:
        raise missing_extra(package or module, extra, what) from None


def missing_extra(package: str, extra: str, what: str = "") -> MissingDependencyError:
    """The one-line error for an absent heavy dependency (``pip install 'hsgon-local[extra]'``)."""
    purpose = f" for {what}" if what else ""
    return MissingDependencyError(
        f"{package} is not installed{purpose}: pip install 'hsgon-local[{extra}]' (or ./install.sh with that extra)"
    )

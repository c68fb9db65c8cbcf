"""The error families every entry point shares.

``UserError`` is what the user must fix (a bad option, file or name, a missing model or key): the
CLI prints it as one line and exits 2. Anything else that escapes is a bug in our code: exit 1, a
short message, and the traceback behind ``--debug`` (or ``HSGON_DEBUG=1``).
"""

from __future__ import annotations


class UserError(Exception):
    """Bad input the user can fix; the message names the thing (option, file, field) and the fix."""


class MissingDependencyError(UserError, ImportError):
    """An optional package is not installed; the message names the extra that brings it."""


def missing_extra(package: str, extra: str, what: str = "") -> MissingDependencyError:
    """The one-line error for an absent heavy dependency (``pip install 'hsgon-local[extra]'``)."""
    purpose = f" for {what}" if what else ""
    return MissingDependencyError(
        f"{package} is not installed{purpose}: pip install 'hsgon-local[{extra}]' (or ./install.sh with that extra)"
    )

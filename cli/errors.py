"""How every command reports a failure: one ``error: ...`` line on stderr and the exit code of the policy.

The codes (documented in :mod:`cli` and ``docs/cli.md``):

- :data:`EXIT_OK` (0): success.
- :data:`EXIT_DATA` (1): bad input data (:class:`datatools.errors.DataError`: a file missing, corrupt or
  inconsistent; its message names the file and sample), or a run that finished with failures it
  reports (``verify`` found bad shards, ``build-occ --strict`` met problems).
- :data:`EXIT_USAGE` (2): a usage error, from click / typer: an unknown option or choice value, a bad
  number, a path that does not exist, an unknown override key.
- :data:`EXIT_DIVERGED` (3): training diverged (``model.train.loop.TrainingDiverged``: more non-finite
  steps than ``train.max_nonfinite``).
"""

from __future__ import annotations

import sys
from contextlib import contextmanager
from typing import Iterator, NoReturn

import typer

from datatools.errors import DataError

__all__ = ["EXIT_OK", "EXIT_DATA", "EXIT_USAGE", "EXIT_DIVERGED", "fail", "handle_errors"]

EXIT_OK = 0
EXIT_DATA = 1
EXIT_USAGE = 2
EXIT_DIVERGED = 3


def fail(message: object, code: int = EXIT_DATA) -> NoReturn:
    """Print ``error: <message>`` on stderr and exit with ``code``."""
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code)


def _is_divergence(exc: BaseException) -> bool:
    # The trainer (and torch) is imported only by the commands that train; when it has not been
    # imported, nothing can have raised its exception.
    trainer = sys.modules.get("model.train.loop")
    return trainer is not None and isinstance(exc, trainer.TrainingDiverged)


@contextmanager
def handle_errors(*also: type[Exception]) -> Iterator[None]:
    """Turn the errors a command expects into a one-line message and the policy's exit code.

    ``DataError`` exits :data:`EXIT_DATA`, ``TrainingDiverged`` :data:`EXIT_DIVERGED`; the exception
    types in ``also`` are reported like a ``DataError``. Anything else (a bug) propagates with its
    traceback; click's usage errors and ``typer.Exit`` pass through untouched.
    """
    try:
        yield
    except (typer.TyperException, typer.Exit, typer.Abort):
        raise  # usage errors and explicit exits (Exit and Abort are RuntimeErrors)
    except DataError as exc:
        fail(exc, EXIT_DATA)
    except Exception as exc:
        if _is_divergence(exc):
            fail(exc, EXIT_DIVERGED)
        if also and isinstance(exc, also):
            fail(exc, EXIT_DATA)
        raise

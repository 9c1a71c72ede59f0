"""The one command-line convention of the console apps, in one place.

Every app is made by :func:`new_app`, so that every command

- takes ``-h`` as well as ``--help``;
- shows a boolean flag as a flag: ``--strict``, ``--progress / --no-progress``, without a value
  (typer's rich help would print ``--strict <bool>``, as if it took one);
- has no shell-completion options.

The conventions of the options themselves (``--progress/--no-progress`` wherever a command shows a
progress bar, ``--quiet`` kept as its alias; an on-by-default switch as a pair; ``--workers``
defaulting to all cores, :func:`datatools.workers.default_workers`) are documented in
``docs/cli.md`` and checked for every command by ``tests/test_cli_help.py``.
"""

from __future__ import annotations

from typing import Any, Optional

import typer
from typer.core import TyperCommand, TyperGroup

__all__ = ["HELP_OPTION_NAMES", "new_app", "FlagCommand", "FlagGroup"]

HELP_OPTION_NAMES: tuple[str, ...] = ("-h", "--help")


def _show_flags_as_flags(params: list[Any]) -> None:
    # A flag's metavar is what the rich help prints in its type column; click's plain help prints
    # none for a flag anyway.
    for param in params:
        if getattr(param, "is_flag", False) and param.metavar is None:
            param.metavar = ""


class _Flags:
    """Shows the command's flags, and its help option, without a value."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        _show_flags_as_flags(self.params)

    def get_help_option(self, ctx: Any) -> Any:
        option = super().get_help_option(ctx)
        if option is not None:
            _show_flags_as_flags([option])
        return option


class FlagCommand(_Flags, TyperCommand):
    """A typer command whose help shows boolean flags without a value."""


class FlagGroup(_Flags, TyperGroup):
    """A typer group (``gaussianad-data``) whose help shows boolean flags without a value."""


class _App(typer.Typer):
    def command(self, name: Optional[str] = None, *, cls: Optional[type[TyperCommand]] = None,
                **kwargs: Any) -> Any:
        return super().command(name, cls=cls or FlagCommand, **kwargs)


def new_app(help: str, **kwargs: Any) -> typer.Typer:
    """A typer app following the convention above; ``kwargs`` go to :class:`typer.Typer`."""
    return _App(add_completion=False, help=help, cls=FlagGroup,
                context_settings={"help_option_names": list(HELP_OPTION_NAMES)}, **kwargs)

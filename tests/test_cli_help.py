"""Every command's ``--help`` against the one command-line convention and against docs/cli.md.

The commands are found from the console scripts of pyproject.toml and their typer apps, so a
command added later is walked too.
"""

from __future__ import annotations

import importlib
import re
from pathlib import Path

import pytest
import typer
from cli_output import unboxed
from typer.testing import CliRunner

from cli import errors

ROOT = Path(__file__).resolve().parents[1]
CLI_DOC = (ROOT / "docs" / "cli.md").read_text(encoding="utf-8")
runner = CliRunner()
WIDE = {"COLUMNS": "400"}  # the rich help shortens long option names to fit narrower terminals


def _scripts() -> dict[str, str]:
    """``[project.scripts]`` of pyproject.toml: console script -> ``module:function``."""
    text = (ROOT / "pyproject.toml").read_text(encoding="utf-8")
    section = re.search(r"^\[project\.scripts\]\s*$(.*?)(?=^\[|\Z)", text, re.M | re.S)
    assert section, "pyproject.toml has no [project.scripts]"
    return dict(re.findall(r'^\s*([\w-]+)\s*=\s*"([\w.]+):\w+"', section.group(1), re.M))


def _commands() -> list[tuple[str, typer.Typer, list[str], object]]:
    """(name as typed, its typer app, the arguments before --help, the click command) for every command."""
    out = []
    for script, target in sorted(_scripts().items()):
        app = importlib.import_module(target.split(":")[0]).app
        command = typer.main.get_command(app)
        subcommands = getattr(command, "commands", None)
        if subcommands:
            out += [(f"{script} {name}", app, [name], sub) for name, sub in sorted(subcommands.items())]
            out.append((script, app, [], command))
        else:
            out.append((script, app, [], command))
    return out


COMMANDS = _commands()
LEAVES = [c for c in COMMANDS if not getattr(c[3], "commands", None)]


def _options(command) -> list:
    return [p for p in command.params if p.param_type_name == "option"]


def _names(param) -> list[str]:
    return [*param.opts, *param.secondary_opts]


def test_the_commands_are_found():
    names = {name for name, *_ in COMMANDS}
    assert {"gaussianad-train", "gaussianad-eval", "gaussianad-data build-occ", "gaussianad-data verify"} <= names


@pytest.mark.parametrize("name, app, args, command", COMMANDS, ids=[c[0] for c in COMMANDS])
def test_help_and_h_list_every_option_with_flags_shown_as_flags(name, app, args, command):
    long = runner.invoke(app, [*args, "--help"], env=WIDE)
    short = runner.invoke(app, [*args, "-h"], env=WIDE)
    assert long.exit_code == 0 == short.exit_code, (long.output, short.output)
    assert long.output == short.output and "Usage:" in long.output
    assert "<bool>" not in long.output, f"{name}: a flag is shown as taking a value"
    for param in _options(command):
        for opt in _names(param):
            if opt.startswith("--"):
                assert opt in long.output, f"{name} --help does not show {opt}"


@pytest.mark.parametrize("name, app, args, command", LEAVES, ids=[c[0] for c in LEAVES])
def test_options_follow_the_convention(name, app, args, command):
    for param in _options(command):
        if getattr(param, "is_flag", False) and param.is_bool_flag:
            if param.default is True:   # on by default: the pair, so that it can be switched off
                off = f"--no-{param.opts[0][2:]}"
                assert off in param.secondary_opts and set(param.secondary_opts) <= {off, "--quiet"}, (
                    f"{name}: {param.opts} is on by default, it needs its --no- form")
            else:                       # off by default: the flag alone
                assert not param.secondary_opts, f"{name}: {param.opts} is off by default, a flag alone"
        assert "--quiet" not in param.opts, f"{name}: --quiet is the alias of --no-progress, not an option"
        if param.name == "progress":
            assert param.opts == ["--progress"] and param.default is True and "--no-progress" in param.secondary_opts
        if param.name == "workers":
            assert param.default is None and param.opts == ["--workers"] and param.min == 1, name
            assert "default: all cores" in (param.help or ""), f"{name}: --workers help"


def test_quiet_is_kept_where_it_was():
    for name in ("gaussianad-data shard", "gaussianad-data verify"):
        command = next(c for n, _, _, c in COMMANDS if n == name)
        progress = next(p for p in _options(command) if p.name == "progress")
        assert "--quiet" in progress.secondary_opts, name


def _doc_commands() -> list[str]:
    """The first column of docs/cli.md's command table."""
    return re.findall(r"^\| `([^`]+)` \|", CLI_DOC, re.M)


def test_every_command_is_in_the_docs_table_and_every_row_is_a_command():
    documented = _doc_commands()
    leaves = [name for name, *_ in LEAVES]
    assert sorted(documented) == sorted(leaves), (
        f"docs/cli.md's command table: missing {sorted(set(leaves) - set(documented))}, "
        f"unknown {sorted(set(documented) - set(leaves))}")


def _by_command() -> dict[str, set[str]]:
    """Each command, under its full name and (for a sub-command) its own, with its option names."""
    out: dict[str, set[str]] = {}
    for name, _, args, command in LEAVES:
        names = {opt for p in _options(command) for opt in _names(p)} | {"--help", "-h"}
        out[name] = names
        if args:
            out[args[0]] = names
    return out


def test_every_option_the_docs_name_exists_where_they_name_it():
    commands = _by_command()
    everywhere = set().union(*commands.values())
    named = set(re.findall(r"(?<![\w-])--[a-z][a-z0-9-]*", CLI_DOC))
    assert named, "docs/cli.md names no option"
    assert not named - everywhere, f"docs/cli.md names options no command has: {sorted(named - everywhere)}"
    # in `COMMAND --option ...`, the option is that command's
    for span in re.findall(r"`([^`\n]+)`", CLI_DOC):
        words = span.split()
        for length in (2, 1):
            head = " ".join(words[:length])
            if head in commands:
                for opt in re.findall(r"(?<![\w-])--[a-z][a-z0-9-]*", span):
                    assert opt in commands[head], f"docs/cli.md: `{span}`: {head} has no {opt}"
                break


def test_the_exit_code_table_is_the_policy():
    table = re.search(r"## Exit codes\n(.*?)\n## ", CLI_DOC, re.S)
    assert table, "docs/cli.md has no Exit codes section"
    codes = {int(c) for c in re.findall(r"^\| (\d+) \|", table.group(1), re.M)}
    assert codes == {errors.EXIT_OK, errors.EXIT_DATA, errors.EXIT_USAGE, errors.EXIT_DIVERGED}


@pytest.mark.parametrize("script, args", [
    ("gaussianad-train", ["--out", "{tmp}/run"]),
    ("gaussianad-eval", ["--out", "{tmp}/m.json", "--checkpoint", "{tmp}/c.pt"]),
])
def test_a_manifest_that_does_not_exist_is_a_usage_error(tmp_path, script, args):
    (tmp_path / "c.pt").write_bytes(b"")
    app = next(a for n, a, _, _ in COMMANDS if n == script)
    res = runner.invoke(app, [a.replace("{tmp}", str(tmp_path)) for a in args]
                        + ["--manifest", str(tmp_path / "nowhere"), "--no-progress"])
    assert res.exit_code == errors.EXIT_USAGE, res.output
    assert "--manifest" in res.stderr and "doesnotexist" in unboxed(res.stderr)

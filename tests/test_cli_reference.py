"""docs/cli.md names every command and every option the CLI has (and no option it lacks)."""

from __future__ import annotations

import re
from pathlib import Path

import typer

from sonar_mast3r.cli.main import build_app

DOC = Path(__file__).resolve().parents[1] / "docs" / "cli.md"


def _commands(cmd, path=()):
    """(path, command) of every leaf command of the typer/click tree."""
    if hasattr(cmd, "commands"):
        for name, sub in cmd.commands.items():
            yield from _commands(sub, (*path, name))
    else:
        yield path, cmd


def test_the_cli_reference_is_complete():
    text = DOC.read_text(encoding="utf-8")
    sections = dict(re.findall(r"^## `([^`]+)`\n(.*?)(?=^## |\Z)", text, re.M | re.S))
    root = typer.main.get_command(build_app())
    seen = set()
    for path, cmd in _commands(root):
        name = " ".join(path)
        seen.add(name)
        assert name in sections, f"docs/cli.md has no section for `{name}`"
        documented = set(re.findall(r"`(--?[a-z][a-z0-9-]*)`", sections[name]))
        flags = {o for p in cmd.params if p.param_type_name == "option" for o in p.opts}
        flags |= {o for p in cmd.params if p.param_type_name == "option" for o in p.secondary_opts}
        flags.discard("--help")
        assert flags <= documented, f"`{name}`: undocumented {sorted(flags - documented)}"
        table = set(re.findall(r"^\| `(--?[a-z][a-z0-9-]*)`", sections[name], re.M))
        assert table <= flags, f"`{name}`: documented but absent {sorted(table - flags)}"
    assert set(sections) == seen, f"sections without a command: {sorted(set(sections) - seen)}"

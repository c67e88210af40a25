"""The documentation matches the code it documents."""

from __future__ import annotations

import re

import click
import pyarrow as pa
import typer
from typer.testing import CliRunner

from exelmap.cli import app
from exelmap.data import schema
from tests.helpers import REPO


def field_names(t: pa.DataType | pa.Schema) -> set[str]:
    names = set()
    fields = list(t) if isinstance(t, pa.Schema) else []
    if isinstance(t, pa.StructType):
        fields = list(t)
    if isinstance(t, pa.ListType | pa.FixedSizeListType):
        return field_names(t.value_type)
    for f in fields:
        names.add(f.name)
        names |= field_names(f.type)
    return names


def test_format_doc_names_every_schema_field() -> None:
    doc = (REPO / "docs" / "format.md").read_text()
    schemas = (
        schema.frames_schema(10),
        schema.maps_schema(10),
        schema.pairs_frames_schema(10),
        schema.CHANGES_SCHEMA,
        schema.predictions_schema(),
    )
    for s in schemas:
        for name in field_names(s):
            assert f"`{name}`" in doc, name


def test_readme_quickstart_has_exactly_two_commands() -> None:
    readme = (REPO / "README.md").read_text()
    block = re.search(r"## Quickstart\n\n```bash\n(.*?)```", readme, re.S)
    assert block is not None
    commands = [line for line in block.group(1).splitlines() if line.strip()]
    assert len(commands) == 2
    assert "pip install" in commands[0] and "exelmap demo" in commands[0] and "pytest" in commands[1]


def test_help_lists_every_command() -> None:
    result = CliRunner().invoke(app, ["--help"])
    assert result.exit_code == 0
    for command in ("prepare", "demo", "synth", "predict", "evaluate", "export"):
        assert command in result.output
        sub = CliRunner().invoke(app, [command, "--help"])
        assert sub.exit_code == 0 and ("--out" in sub.output or command == "export")


def _commands(group: click.Command, path: tuple[str, ...] = ()) -> list[tuple[tuple[str, ...], click.Command]]:
    found = [(path, group)]
    for name, sub in getattr(group, "commands", {}).items():
        found += _commands(sub, (*path, name))
    return found


def test_help_shows_every_option_text_whole() -> None:
    """Every option's help text reaches `--help` whole: rich reads an unescaped `[...]` as markup and drops it
    (the defaults that follow "[default:" had vanished)."""
    runner = CliRunner()
    for path, command in _commands(typer.main.get_command(app)):
        output = runner.invoke(app, [*path, "--help"], env={"COLUMNS": "200"}).output
        shown = " ".join(re.sub(r"[│╭╮╰╯─]", " ", output).split())
        for param in command.params:
            text = getattr(param, "help", None)
            if text:
                expected = " ".join(text.replace("\\[", "[").split())
                assert expected in shown, (" ".join(path), param.name, expected)

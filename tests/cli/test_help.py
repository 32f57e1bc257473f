"""`pilco --help` and every command's --help: plain placeholders, no `<bool>`, whole sentences.

What "a docstring sentence broken across the help's lines" means here: within one paragraph of
a command's description (the text between the usage line and the first panel), a line ends
only where the next word would not have fitted on it at the help's width. Typer's own
rendering kept the docstring's source line breaks after the first paragraph, so a sentence
stopped in mid-line and went on below ("... finite values, control" / "bounds); ...").
"""

from __future__ import annotations

import inspect
import re

import pytest
import typer.rich_utils

from pilco_cli.app import app

WIDTH = 80
_ANSI = re.compile(r"\x1b\[[0-9;]*m")


def _commands() -> list[list[str]]:
    group = typer.main.get_command(app)
    return [[]] + [[name] for name in group.commands]


def _help(cli, monkeypatch, args: list[str]) -> str:
    monkeypatch.setattr(typer.rich_utils, "MAX_WIDTH", WIDTH)
    result = cli(*args, "--help")
    assert result.exit_code == 0, result.output
    return _ANSI.sub("", result.output)


def _description(text: str) -> list[list[str]]:
    """The description's paragraphs (lists of stripped lines) between Usage and the panels."""
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if "Usage:" in line) + 1
    end = next(i for i, line in enumerate(lines) if line.startswith("╭"))
    paragraphs: list[list[str]] = [[]]
    for line in lines[start:end]:
        if line.strip():
            paragraphs[-1].append(line.strip())
        elif paragraphs[-1]:
            paragraphs.append([])
    return [p for p in paragraphs if p]


@pytest.mark.parametrize("args", _commands(), ids=lambda a: " ".join(a) or "pilco")
def test_help_has_no_placeholders_or_bool_types(cli, monkeypatch, args):
    text = _help(cli, monkeypatch, args)
    assert not re.search(r"\{[^}]*\}", text), text
    assert "<bool>" not in text and "<list[" not in text and " range>" not in text, text
    usage = next(line for line in text.splitlines() if "Usage:" in line)
    # arguments in capitals, each once: `RUN`, `CONFIG`, `FILE...` (not `{FILE...}...`)
    assert not re.search(r"\.\.\.\.\.\.|[a-z]+\}", usage), usage


@pytest.mark.parametrize("args", _commands(), ids=lambda a: " ".join(a) or "pilco")
def test_help_wraps_docstring_sentences_only_at_the_width(cli, monkeypatch, args):
    text = _help(cli, monkeypatch, args)
    group = typer.main.get_command(app)
    command = group.commands[args[0]] if args else group
    doc = inspect.cleandoc((command.callback.__doc__ if args else app.info.help) or "")
    paragraphs = _description(text)
    # every docstring paragraph is shown whole, its words intact and in order
    flat = " ".join(" ".join(p) for p in paragraphs)
    for para in doc.split("\n\n"):
        assert " ".join(para.split()) in flat, (para, text)
    # a line ends only where the next word would not fit (the text has 1 column margins)
    for para in paragraphs:
        for line, following in zip(para, para[1:], strict=False):
            assert len(line) + 1 + len(following.split()[0]) > WIDTH - 2, (line, following)

"""The one flag machinery of the ``qlearn`` command.

Every config flag is a field of a frozen dataclass: one flag per field, typed from its
default (bool, int, float, comma-separated tuple of ints, str), named by ``flag`` (``_``
-> ``-``; ``FLAG_NAMES`` spells a few differently) and documented by the field's entry in
the class docstring's ``Attributes:`` section, then "(default: X)". A usage error is one
line on stderr and exit status 2; so is a ConfigError, printed by ``error_line`` as
``--flag=value: allowed``.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import re
from pathlib import Path

# Field names whose flag is spelled differently (for every command).
FLAG_NAMES = {"num_seeds": "seeds", "num_episodes": "episodes", "slip_prob": "slip"}

_NEGATIVE_NUMBER = re.compile(r"^-(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$")
_ENTRY = re.compile(r"^(\w+(?:\s*,\s*\w+)*):\s*(.*)$")


class Parser(argparse.ArgumentParser):
    """argparse, but a usage error is a single line, and -1e-3 reads as a number."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._negative_number_matcher = _NEGATIVE_NUMBER

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message}\n")


def flag(field: str) -> str:
    """The command-line flag of a config field: ``learning_rate`` -> ``--learning-rate``."""
    return "--" + FLAG_NAMES.get(field, field).replace("_", "-")


def error_line(error) -> str:
    """A ConfigError as the CLI prints it: ``qlearn: error: --flag=value: allowed``."""
    return f"qlearn: error: {error.as_flag(FLAG_NAMES)}"


def parse_bool(text: str) -> bool:
    lowered = text.lower()
    if lowered in ("true", "1", "yes", "on"):
        return True
    if lowered in ("false", "0", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"invalid boolean value: {text!r} (use true or false)")


def parse_sizes(text: str) -> tuple[int, ...]:
    """"128,128" -> (128, 128); an empty entry ("128,,128", "128,") is refused."""
    try:
        return tuple(int(part) for part in text.replace(" ", "").split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"invalid layer sizes: {text!r} (use comma-separated integers, e.g. 128,128)"
        ) from None


def parse_path(text: str) -> Path:
    """A path flag's value; the empty string (which would mean the current folder) is
    refused."""
    if not text.strip():
        raise argparse.ArgumentTypeError(f"invalid path: {text!r} (an empty path would "
                                         f"write into the current folder)")
    return Path(text)


def _item_parser(default):
    """How one value of a field with this default is read from the command line."""
    if isinstance(default, bool):
        return parse_bool
    if isinstance(default, int):
        return int
    if isinstance(default, float):
        return float
    if isinstance(default, tuple):
        return parse_sizes
    return str


def _metavar(parse) -> str:
    return {parse_bool: "BOOL", int: "INT", float: "FLOAT", parse_sizes: "N,N,..."}.get(
        parse, "STR")


def _list_parser(item, separator: str):
    """Parse "a,b,c" into [item(a), item(b), item(c)] (alternatives for a comparison)."""
    def parse(text: str) -> list:
        return [item(part) for part in text.split(separator)]

    return parse


@functools.lru_cache(maxsize=None)
def field_docs(cls) -> dict[str, str]:
    """Field name -> its description in ``cls``'s docstring ``Attributes:`` section.

    An entry is ``name: text`` (or ``name_a, name_b: text`` for several fields), its
    continuation lines indented deeper; whitespace is collapsed to single spaces.
    """
    lines = (cls.__doc__ or "").expandtabs().splitlines()
    docs: dict[str, str] = {}
    start = next((i for i, line in enumerate(lines) if line.strip() == "Attributes:"), None)
    if start is None:
        return docs
    section_indent = len(lines[start]) - len(lines[start].lstrip())
    entry_indent, names = None, []
    for line in lines[start + 1:]:
        if not line.strip():
            continue
        indent = len(line) - len(line.lstrip())
        if indent <= section_indent:
            break
        match = _ENTRY.match(line.strip())
        if match and (entry_indent is None or indent <= entry_indent):
            entry_indent = indent
            names = [name.strip() for name in match.group(1).split(",")]
            for name in names:
                docs[name] = match.group(2)
        else:
            for name in names:
                docs[name] += " " + line.strip()
    return docs


def _group(parser: argparse.ArgumentParser, title: str | None):
    """The parser's argument group of this title (made on first use); None: the parser."""
    if not title:
        return parser
    for group in parser._action_groups:
        if group.title == title:
            return group
    return parser.add_argument_group(title)


def add_config_flags(parser: argparse.ArgumentParser, cls, skip=(), as_lists=False,
                     types=None, shown_defaults=None, group: str | None = None,
                     groups: dict | None = None) -> None:
    """One flag per field of the dataclass ``cls``, typed from its default.

    Every flag's value defaults to None (``given`` collects those set). With ``as_lists``
    each flag takes comma-separated alternatives (layer sizes: separated by "/", as in
    64,64/128,128) and parses to a list. ``types``: field -> parser for fields whose
    default (None) says nothing; ``shown_defaults``: field -> what "(default: X)" says.
    ``groups`` (title -> field names) places flags in ``--help``'s argument groups; the
    other fields go to the group ``group`` (None: the parser's own options).
    """
    docs = field_docs(cls)
    placed = {name: title for title, names in (groups or {}).items() for name in names}
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        default = f.default
        item = (types or {}).get(f.name) or _item_parser(default)
        shown = (shown_defaults or {}).get(f.name, default)
        text = f"{_plain(docs[f.name])} " if f.name in docs else ""
        kwargs = dict(dest=f.name, default=None, metavar=_metavar(item),
                      help=f"{text}(default: {shown})".replace("%", "%%"))
        if as_lists:
            kwargs.update(type=_list_parser(item, "/" if isinstance(default, tuple) else ","))
            kwargs["metavar"] += ",..."
        elif item is parse_bool:
            kwargs.update(type=item, nargs="?", const=True)
        else:
            kwargs.update(type=item)
        _group(parser, placed.get(f.name, group)).add_argument(flag(f.name), **kwargs)


def _plain(text: str) -> str:
    """A docstring's text as --help shows it: ``code`` markup as plain words."""
    return text.replace("``", "")


def given(args: argparse.Namespace, cls, skip=()) -> dict:
    """The fields of ``cls`` set on the command line (flags added by add_config_flags)."""
    return {f.name: getattr(args, f.name) for f in dataclasses.fields(cls)
            if f.name not in skip and getattr(args, f.name, None) is not None}

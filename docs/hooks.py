"""mkdocs hook: the option tables of the command pages, built from `paco.cli`'s parsers.

A page holds `<!-- paco-options: COMMAND -->`; at build time it becomes one table per option
group of `paco COMMAND` (option, default, help), then the parser's epilog if it has one. The
help texts come from the parsers themselves, so `--help` and the manual cannot drift apart.
"""

from __future__ import annotations

import argparse
import functools
import html
import re

from mkdocs.exceptions import PluginError

from paco.cli import build_parser

PLACEHOLDER = re.compile(r"<!-- paco-options: ([a-z]+) -->")
CODE_SPAN = re.compile(r"(`[^`]*`)")
MARKDOWN_SPECIALS = str.maketrans({"*": r"\*", "_": r"\_", "[": r"\[", "]": r"\]", "|": "&#124;"})


def on_page_markdown(markdown: str, page, config, files) -> str:
    """Replace every placeholder on the page with its command's options."""
    return PLACEHOLDER.sub(lambda match: options_reference(match.group(1)), markdown)


@functools.cache
def subcommand_parsers() -> dict[str, argparse.ArgumentParser]:
    """Each `paco` subcommand's parser, by name, as `paco --help` builds them."""
    parser = build_parser()
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    raise PluginError("paco.cli.build_parser() has no subcommands")


def options_reference(command: str) -> str:
    """The Markdown of one command's option tables and epilog."""
    parsers = subcommand_parsers()
    if command not in parsers:
        raise PluginError(f"<!-- paco-options: {command} -->: no such command (have {', '.join(parsers)})")
    parser = parsers[command]
    formatter = parser._get_formatter()
    sections = [
        _options_table(title, actions, formatter, first=index == 0)
        for index, (title, actions) in enumerate(_groups(parser).items())
    ]
    if parser.epilog:
        sections.append(f"`paco {command} --help` ends with:\n\n```text\n{parser.epilog.strip()}\n```")
    return "\n\n".join(sections) + "\n"


def _groups(parser: argparse.ArgumentParser) -> dict[str, list[argparse.Action]]:
    """The documented actions of each option group, in order; groups of one title merged."""
    groups: dict[str, list[argparse.Action]] = {}
    for group in parser._action_groups:
        actions = [a for a in group._group_actions if a.help != argparse.SUPPRESS
                   and not isinstance(a, argparse._HelpAction)]
        if actions:
            groups.setdefault(group.title or "options", []).extend(actions)
    return groups


def _options_table(title: str, actions: list[argparse.Action], formatter: argparse.HelpFormatter,
                   first: bool) -> str:
    """One group's table; every group but the first gets its title as a heading."""
    rows = ["| option | default | help |", "|---|---|---|"]
    for action in actions:
        invocation = formatter._format_action_invocation(action)
        help_text = formatter._expand_help(action) if action.help else ""
        rows.append(f"| `{invocation}` | {_default(action)} | {_escape(help_text)} |")
    heading = "" if first else f"### {title[:1].upper()}{title[1:]}\n\n"
    return heading + "\n".join(rows)


def _default(action: argparse.Action) -> str:
    """The default as code, or nothing where the parser leaves it unset."""
    default = action.default
    if default is None or default is False or default == [] or default == argparse.SUPPRESS:
        return ""
    return f"`{default}`"


def _escape(text: str) -> str:
    """Help text for a table cell: code spans kept, Markdown and HTML specials escaped elsewhere."""
    parts = CODE_SPAN.split(" ".join(text.split()))
    return "".join(part if part.startswith("`") else html.escape(part, quote=False).translate(
        MARKDOWN_SPECIALS) for part in parts)

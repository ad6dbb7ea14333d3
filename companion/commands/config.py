"""``companion config``: print the defaults, the reference, or check a file."""

from __future__ import annotations

import argparse

from ..config import load_config, markdown_reference, to_toml


def configure_parser(p: argparse.ArgumentParser) -> None:
    p.description = ("Print the default configuration as TOML (a starting companion.toml), the Markdown "
                     "reference of every key (--markdown, the text of docs/config.md), or check a file.")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--markdown", action="store_true", help="print docs/config.md")
    g.add_argument("--check", metavar="FILE", help="validate FILE and print it with defaults filled in")


def run(args) -> int:
    if args.markdown:
        print(markdown_reference(), end="")
    else:
        print(to_toml(load_config(args.check)), end="")
        if args.check:
            print(f"# {args.check}: OK")
    return 0

"""``companion data``: fetch the public real data sets and list where they are.

    companion data list
    companion data fetch                          # every set, from its origin (docs/data.md)
    companion data fetch --set middlebury2014 --from /mnt/usb/data
    companion data fetch --set zed_stereo_pairs --dir /srv/data

Sets go under the data root (``--dir``, else $COMPANION_DATA, else ~/.cache/companion/data); every
file is checked against its sha256 in companion/datasets.json before it is put in place.
"""

from __future__ import annotations

import argparse
import os
import sys

from .. import datasets
from ..errors import ConfigError, DataError


def configure_parser(p: argparse.ArgumentParser) -> None:
    p.epilog = ("The data root is --dir, else $COMPANION_DATA, else $XDG_CACHE_HOME/companion/data "
                "(~/.cache/companion/data). Sets, sizes, origins and licences: docs/data.md.")
    sub = p.add_subparsers(dest="data_command", metavar="{fetch,list}")
    f = sub.add_parser("fetch", help="download (or copy --from) sets into the data root, sha256-checked")
    f.add_argument("--set", dest="sets", action="append", metavar="NAME",
                   help=f"a set to fetch, repeatable: {', '.join(datasets.set_names())} or all (default all)")
    f.add_argument("--from", dest="source", metavar="DIR",
                   help="copy from a local folder laid out as the data root (DIR/<set>/<file>) instead of "
                        "downloading")
    f.add_argument("--dir", metavar="DIR", help="data root to fetch into (default: the resolver's)")
    f.add_argument("--quiet", action="store_true", help="no progress bars")
    ls = sub.add_parser("list", help="the sets, where they are, complete / partial / missing, bytes")
    ls.add_argument("--dir", metavar="DIR", help="data root to look in (default: the resolver's)")


def run(args) -> int:
    command = getattr(args, "data_command", None)
    if command == "fetch":
        return _fetch(args)
    if command == "list":
        print(list_text(args.dir))
        return 0
    raise ConfigError("give a subcommand: fetch or list (companion data --help)")


def _fetch(args) -> int:
    names = _chosen(args.sets or ["all"])
    if args.source and not os.path.isdir(args.source):
        raise ConfigError(f"--from {args.source}: not a folder")
    for name in names:
        r = datasets.fetch_set(name, args.dir, source_dir=args.source, quiet=args.quiet)
        for w in r["warnings"]:
            print(f"warning: {w}", file=sys.stderr)
        print(f"{name}: complete in {r['folder']} ({r['fetched']} files fetched, {_mb(r['bytes'])}; "
              f"{r['kept']} already there)")
    return 0


def _chosen(values: list[str]) -> list[str]:
    names = []
    for v in values:
        for n in (datasets.set_names() if v == "all" else [v]):
            try:
                n = datasets.canonical(n)
            except DataError as exc:
                raise ConfigError(f"--set {v}: {exc}") from exc
            if n not in names:
                names.append(n)
    return names


def list_text(root=None, manifest: dict | None = None) -> str:
    """One line per set: name, state, files and bytes present of the totals, folder."""
    manifest = manifest or datasets.load_manifest()
    where, why = datasets.data_root_and_why(root)
    lines = [f"data root: {where} ({why})"]
    states = [datasets.status(name, where, manifest) for name in datasets.set_names(manifest)]
    for st in states:
        lines.append(f"  {st['set']:<20} {st['state']:<8} {st['files']:>3}/{st['files_total']:<3} files  "
                     f"{_mb(st['bytes']):>8} of {_mb(st['bytes_total']):>8}  {st['folder']}")
    if any(st["state"] != "complete" for st in states):
        lines.append("fetch what is missing: companion data fetch --set NAME (or all; --from DIR for a local copy)")
    return "\n".join(lines)


def _mb(n_bytes: int) -> str:
    return f"{n_bytes / 1e6:.1f} MB"

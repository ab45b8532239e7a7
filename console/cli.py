"""The `stitch` command line: discovers the command modules in ``console.commands``."""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys
from typing import Callable

from console import commands
from console.errors import UserError

GROUPS = {
    "bench": "benchmarks: print a table, write JSON",
    "train": "train the small models shipped with stitch",
    "log": "inspect the durable event log",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="stitch", description="STITCH 2.0 augmented-dexterity suturing"
    )
    top = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    groups: dict[str, argparse._SubParsersAction] = {}
    for name, help_ in GROUPS.items():
        g = top.add_parser(name, help=help_)
        groups[name] = g.add_subparsers(dest="subcommand", metavar="NAME", required=True)

    def add(group: str | None, name: str, help: str) -> argparse.ArgumentParser:
        target = top if group is None else groups[group]
        return target.add_parser(name, help=help, description=help)

    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        module = importlib.import_module(f"{commands.__name__}.{info.name}")
        register: Callable = module.register
        register(add)
    return parser


def main(argv: list[str] | None = None) -> int:
    from console.weights import keep_onednn_shapes

    keep_onednn_shapes()  # before any command touches torch
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except UserError as exc:
        print(f"stitch: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("stitch: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

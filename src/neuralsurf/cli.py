"""The ``neuralsurf`` command: one subcommand per module in ``neuralsurf.commands``.

Every command module has ``add_parser(subparsers)`` and ``run(args) -> int``. A
:class:`NeuralsurfError` anywhere becomes one line on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import sys

from neuralsurf.commands import demo, eval, fit, info, mesh, process, render
from neuralsurf.errors import NeuralsurfError

COMMANDS = (info, process, fit, mesh, eval, render, demo)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="neuralsurf",
        description="Neural surface reconstruction (Neuralangelo): photos to triangle meshes.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in COMMANDS:
        module.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except NeuralsurfError as exc:
        print(f"neuralsurf: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("neuralsurf: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

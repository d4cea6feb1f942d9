"""The ``neuralsurf`` command: one subcommand per module in ``neuralsurf.commands``.

Every command module has ``add_parser(subparsers)`` and ``run(args) -> int``. A
:class:`NeuralsurfError` anywhere becomes one line on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import sys
from typing import NoReturn

from neuralsurf.commands import demo, eval, fit, info, mesh, process, render, view
from neuralsurf.errors import NeuralsurfError
from neuralsurf.native import cpu_settings

COMMANDS = (info, process, fit, mesh, eval, render, view, demo)


class Parser(argparse.ArgumentParser):
    """Usage mistakes are bad input too: one line on stderr and exit code 2, like every error."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"neuralsurf: {message} (see '{self.prog} --help')\n")


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(
        prog="neuralsurf",
        description="Neural surface reconstruction (Neuralangelo): photos to triangle meshes.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in COMMANDS:
        module.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parser.parse_args(argv)
    args.argv = argv  # for commands that relaunch themselves (fit --nproc)
    try:
        with cpu_settings():
            return int(args.func(args) or 0)
    except NeuralsurfError as exc:
        print(f"neuralsurf: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("neuralsurf: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

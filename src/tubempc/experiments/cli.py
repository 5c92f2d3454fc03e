"""Command line: parses arguments, calls the library, maps errors to exit codes (0, 1, 2)."""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence

import tubempc
from tubempc.errors import InvalidInputError
from tubempc.sim.scenarios import scenarios

log = logging.getLogger("tubempc")


class _Parser(argparse.ArgumentParser):
    """argparse that reports usage errors as one line and exit code 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        raise InvalidInputError(message)


def _cmd_scenarios(args: argparse.Namespace) -> int:
    for s in scenarios():
        print(s.describe())
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The `tubempc` argument parser with its sub-commands."""
    parser = _Parser(prog="tubempc", description=tubempc.__doc__)
    parser.add_argument("--version", action="version", version=f"tubempc {tubempc.__version__}")
    sub = parser.add_subparsers(dest="command", parser_class=_Parser)
    sub.add_parser("scenarios", help="list the registered scenarios").set_defaults(
        func=_cmd_scenarios)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `tubempc` console script."""
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    try:
        args = build_parser().parse_args(argv)
        if args.command is None:
            raise InvalidInputError("missing command; see 'tubempc --help'")
        return args.func(args)
    except InvalidInputError as exc:
        print(f"tubempc: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("tubempc: interrupted", file=sys.stderr)
        return 1
    except Exception as exc:  # noqa: BLE001 - one line for the user, no traceback
        print(f"tubempc: failed: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())

"""Options that several commands share, and the protocol each command module registers with."""
from __future__ import annotations

import argparse
import sys
from typing import Any, Protocol, Sequence

__all__ = ["RenamedOption", "SubParsers", "add_overrides_option", "add_overwrite_option", "add_threads_option",
           "threads_override"]


class SubParsers(Protocol):
    """What ``ArgumentParser.add_subparsers()`` returns, as the command modules use it."""

    def add_parser(self, name: str, **kwargs: Any) -> argparse.ArgumentParser: ...


class RenamedOption(argparse.Action):
    """A hidden option under its former name: stores into the new option's ``dest`` and says the new name.

    ``p.add_argument("--mode", action=RenamedOption, new="--transpose-mode", dest="transpose_mode",
    choices=..., help=argparse.SUPPRESS)``.
    """

    def __init__(self, option_strings: Sequence[str], dest: str, new: str, **kwargs: Any) -> None:
        self.new = new
        kwargs.setdefault("default", argparse.SUPPRESS)  # the new option's default stands
        super().__init__(option_strings, dest, **kwargs)

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any,
                 option_string: str | None = None) -> None:
        print(f"{parser.prog}: warning: {option_string} is now {self.new}; write {self.new} {values}",
              file=sys.stderr)
        setattr(namespace, self.dest, values)


def add_overrides_option(p: argparse.ArgumentParser, help: str) -> None:
    """``--set KEY=VALUE`` (repeatable), into ``args.overrides``."""
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help=help)


def add_overwrite_option(p: argparse.ArgumentParser, help: str = "replace existing outputs") -> None:
    """``--overwrite``."""
    p.add_argument("--overwrite", action="store_true", help=help)


def add_threads_option(p: argparse.ArgumentParser) -> None:
    """``--threads N|auto``, read by :func:`threads_override`."""
    p.add_argument("--threads", default=None, metavar="N|auto",
                   help="torch threads per process (default: the config's threads, auto: the cores shared among "
                        "the workers, fewer on a loaded machine; LFDECONV_THREADS=N sets the cores)")


def threads_override(args: argparse.Namespace) -> list[str]:
    """``--threads N`` is ``--set threads=N`` (given last, so it wins)."""
    return [] if args.threads is None else [f"threads={args.threads}"]

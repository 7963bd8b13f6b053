"""Conventions every command line of the toolkit shares (turbo-profile, turbo-curves,
turbo-eval): argument errors are one line and exit 2; Ctrl-C exits 130."""

from __future__ import annotations

import argparse
from typing import NoReturn

EXIT_USAGE = 2
EXIT_INTERRUPTED = 130
"""128 + SIGINT, as shells report a command stopped by Ctrl-C."""


class OneLineParser(argparse.ArgumentParser):
    """argparse with the one-line error the toolkit promises (no usage dump); subparsers
    made with `parser_class=OneLineParser` keep it."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"{self.prog.split()[0]}: error: {message}\n")

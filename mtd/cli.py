"""The command lines' argument parser: a malformed command line is one line and exit 2.

Every ``python -m mtd.*`` command refuses bad input with a one-line ``error: ...`` and exit
status 2 before anything starts (README). argparse prints its whole usage block first; this
parser prints the message and where the arguments are listed instead.
"""

from __future__ import annotations

import argparse

EXIT_USAGE = 2


class OneLineParser(argparse.ArgumentParser):
    def error(self, message: str):
        """An unknown flag, ``--steps abc``, a refused value: one line, exit 2."""
        self.exit(EXIT_USAGE, f"error: {' '.join(message.split())} ({self.prog} --help lists "
                              "the arguments)\n")

"""What every command line of the project shares: logging, and one line for a user's mistake.

Each `python -m` ends with `cli.run(main)`. An `InputError` (mambaglue_loc.errors: a missing
folder, an unreadable file, an unknown preset, a bad option) prints `error: <message>` on
stderr and exits with status 2, like argparse's own errors; `--verbose` (which every
`cli.ArgumentParser` accepts) adds the traceback. Any other exception is a bug of ours and keeps
its traceback. The path types (`folder`, `file`, `file_or_folder`) check an option before
anything runs, so the message names the option: `error: --dataset /nonexistent: no such folder`.
"""

from __future__ import annotations

import argparse
import logging
import re
import sys
import traceback
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NoReturn

from .errors import InputError

LOG_FORMAT = "[%(asctime)s %(levelname)s] %(message)s"


class ArgumentParser(argparse.ArgumentParser):
    """argparse with `--verbose`, whose errors are one line naming the option, exit status 2."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        if "--verbose" not in self._option_string_actions:  # a parent may have added it
            self.add_argument(
                "--verbose", action="store_true", help="on an error, also show the traceback"
            )

    def error(self, message: str) -> NoReturn:
        # argparse says "argument --x: value: what"; the usage it prints first is left out.
        message = re.sub(r"^argument ([^:\s]+): ", r"\1 ", message)
        self.exit(2, f"error: {message}\n")


def _existing(text: str, is_kind: Callable[[Path], bool], kind: str) -> Path:
    path = Path(text)
    if not path.exists():
        raise argparse.ArgumentTypeError(f"{text}: no such {kind}")
    if not is_kind(path):
        raise argparse.ArgumentTypeError(f"{text}: not a {kind}")
    return path


def folder(text: str) -> Path:
    """argparse `type` of an option that names an existing folder."""
    return _existing(text, Path.is_dir, "folder")


def file(text: str) -> Path:
    """argparse `type` of an option that names an existing file."""
    return _existing(text, Path.is_file, "file")


def file_or_folder(text: str) -> Path:
    """argparse `type` of an option that names an existing file or folder."""
    return _existing(text, Path.exists, "file or folder")


def one_line(error: BaseException) -> str:
    """The message of an error on one line (h5py's and pycolmap's may hold line breaks)."""
    return " ".join(str(error).split())


def run(
    main: Callable[[list[str]], Any],
    argv: Sequence[str] | None = None,
    *,
    log_format: str = LOG_FORMAT,
) -> NoReturn:
    """Set up logging, run `main(argv)` and exit: main's int status (else 0); status 2 and one
    line for an `InputError` (with its traceback under `--verbose`); other errors raise on."""
    argv = list(sys.argv[1:] if argv is None else argv)
    verbose = "--verbose" in argv
    logging.basicConfig(level=logging.INFO, format=log_format)
    try:
        status = main(argv)
    except InputError as error:
        if verbose:
            traceback.print_exc()
        sys.stderr.write(f"error: {one_line(error)}\n")
        sys.exit(2)
    sys.exit(status if isinstance(status, int) and not isinstance(status, bool) else 0)

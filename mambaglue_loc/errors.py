"""Errors in what the user gave (a file, a folder, an option), told apart from our bugs.

The library raises these where it validates its input; the command lines (`mambaglue_loc.cli`)
print their message as one line and exit with status 2, while any other exception keeps its
traceback. Each is also the builtin its callers already catch (ValueError, FileNotFoundError,
KeyError), so code written against the builtins keeps working.
"""

from __future__ import annotations


class InputError(ValueError):
    """Something the user gave is wrong: its message names the file, item or option, and what."""


class MissingInputError(InputError, FileNotFoundError):
    """A file or folder the user named (or one a step needs from an earlier step) is absent."""


class UnknownNameError(InputError, KeyError):
    """A name the input does not hold: an image or pair absent from a file, an unknown preset."""

    def __str__(self) -> str:  # KeyError would show the message quoted, as a repr
        return str(self.args[0]) if len(self.args) == 1 else super().__str__()

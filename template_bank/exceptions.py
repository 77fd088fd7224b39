"""Errors raised by ``template_bank``.

Every message names the file and, where it applies, the dataset and the row, so that a person
who receives a bank from another team can tell what is wrong without opening a debugger.
"""

from __future__ import annotations


class BankError(Exception):
    """Base class: anything wrong with a bank file or with a request made of it."""


class NotABankError(BankError):
    """The file is missing, unreadable, truncated, or an HDF5 file that is not a template bank."""


class SchemaVersionError(BankError):
    """The file's schema major version is not one this library can read."""


class DiskFullError(BankError):
    """The output's file system has no room for the next write (a runtime failure: exit 1)."""


class IncompleteBankError(BankError):
    """The ``complete`` flag is missing or false: the writer did not finish."""


class ValidationError(BankError):
    """The bank breaks the contract in ``SCHEMA.md``; ``problems`` lists every finding."""

    def __init__(self, path: str, problems: list[str]):
        self.path = str(path)
        self.problems = list(problems)
        shown = "\n  ".join(self.problems[:20])
        more = f"\n  ... and {len(self.problems) - 20} more" if len(self.problems) > 20 else ""
        super().__init__(f"{self.path}: invalid template bank ({len(self.problems)} problems):\n  "
                         f"{shown}{more}")

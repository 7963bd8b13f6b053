"""The one error of the formats layer, so callers tell bad files (exit 2) from bugs."""

from __future__ import annotations


class FormatError(ValueError):
    """A file (or record) that is not one this toolkit reads; the message names the file."""

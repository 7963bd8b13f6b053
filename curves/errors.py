"""Errors of the curve compiler, so the CLI can tell bad input (exit 2) from a bad bundle."""

from __future__ import annotations


class CurvesInputError(ValueError):
    """Input the compiler refuses: the message names the file, row or option at fault."""


class BundleError(CurvesInputError):
    """A bundle that does not verify: unreadable, tampered, or internally inconsistent."""


class SolverError(RuntimeError):
    """An ILP solver did not prove an optimum (status, time limit, or too many re-solves)."""

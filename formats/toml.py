"""TOML on every supported Python: the standard library's `tomllib` from 3.11, its backport
`tomli` (a base dependency there) on 3.10."""

from __future__ import annotations

import sys

if sys.version_info >= (3, 11):
    from tomllib import TOMLDecodeError, loads
else:
    from tomli import TOMLDecodeError, loads

__all__ = ["TOMLDecodeError", "loads"]

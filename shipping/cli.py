"""`turbo-curves repo|publish|fetch`: the shipping subcommands (docs/shipping.md).

`add_shipping_commands` adds them to turbo-curves' subparsers; bad input raises
ShippingInputError (a CurvesInputError: one line, exit 2, nothing written), and a fetch the
repository refuses exits 1 with the installed bundle left in use.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from datetime import timedelta
from typing import Any

from shipping.repository import (
    ROLES,
    ShippingInputError,
    init,
    parse_period,
    publish,
    resign,
    rotate_root,
)
from shipping.vehicle import FetchRefused, fetch, installed

PROG = "turbo-curves"


def _role_items(items: Sequence[str], option: str) -> dict[str, str]:
    found = {}
    for item in items:
        role, sep, value = item.partition("=")
        if not sep or role not in ROLES or not value:
            raise ShippingInputError(f"{option} {item!r} is not ROLE=VALUE, ROLE one of {ROLES}")
        found[role] = value
    return found


def _thresholds(items: Sequence[str]) -> dict[str, int]:
    found = {}
    for role, value in _role_items(items, "--threshold").items():
        if not value.isdigit():
            raise ShippingInputError(f"--threshold {role}={value}: not a whole number")
        found[role] = int(value)
    return found


def _period(text: str | None) -> timedelta | None:
    return None if text is None else parse_period(text)


def cmd_repo_init(args: argparse.Namespace) -> int:
    keys: dict[str, list[str]] = {}
    for item in args.key:
        for role, path in _role_items([item], "--key").items():
            keys.setdefault(role, []).append(path)
    expires = {r: parse_period(p) for r, p in _role_items(args.expires, "--expires").items()}
    root = init(args.dir, args.keys, _thresholds(args.threshold), expires, keys)
    print(f"initialised {args.dir} (keys in {args.keys}); provision vehicles with {root}")
    return 0


def cmd_repo_rotate_root(args: argparse.Namespace) -> int:
    threshold = None if args.threshold is None else _thresholds([f"root={args.threshold}"])["root"]
    version = rotate_root(args.dir, args.keys, threshold, _period(args.expires))
    print(f"{args.dir}: root version {version}, signed by the old and the new root keys")
    return 0


def cmd_repo_resign(args: argparse.Namespace) -> int:
    version = resign(args.dir, args.keys, _period(args.expires))
    print(f"{args.dir}: re-signed targets version {version}, snapshot and timestamp")
    return 0


def cmd_publish(args: argparse.Namespace) -> int:
    published = publish(
        args.bundle, args.repo, args.keys, args.vehicle_class, _period(args.expires)
    )
    print(
        f"published {args.bundle} as {published.target} "
        f"(bundle {published.custom['bundle_id'][:16]}, sequence {published.custom['sequence']})"
    )
    return 0


def cmd_fetch(args: argparse.Namespace) -> int:
    try:
        result = fetch(args.repo, args.root, args.state, args.vehicle_class)
    except FetchRefused as exc:
        record = installed(args.state)
        stays = (
            f"installed bundle {record['custom']['bundle_id'][:16]} stays in use"
            if record
            else "nothing is installed"
        )
        print(f"{PROG}: fetch refused: {exc}; {stays}", file=sys.stderr)
        return 1
    word = "installed" if result.status == "installed" else "already current:"
    print(f"{word} {result.target} (sequence {result.custom['sequence']}, {result.seconds:.2f} s)")
    return 0


def add_shipping_commands(sub: Any) -> None:
    """Add `repo init|rotate-root|resign`, `publish` and `fetch` to turbo-curves."""
    repo = sub.add_parser("repo", help="create and maintain a signed bundle repository")
    repo_sub = repo.add_subparsers(dest="repo_command", required=True, parser_class=type(repo))
    p = repo_sub.add_parser("init", help="new keys and initial signed metadata")
    p.add_argument("dir", help="the folder to serve (metadata/, targets/)")
    p.add_argument("--keys", required=True, help="folder for the private keys (not served)")
    p.add_argument("--threshold", action="append", default=[], metavar="ROLE=N")
    p.add_argument("--expires", action="append", default=[], metavar="ROLE=PERIOD")
    p.add_argument("--key", action="append", default=[], metavar="ROLE=PEM")
    p.set_defaults(func=cmd_repo_init)
    p = repo_sub.add_parser("rotate-root", help="new root keys, signed by the old and new ones")
    p.add_argument("dir")
    p.add_argument("--keys", required=True)
    p.add_argument("--threshold", help="how many new root keys must sign (default: as before)")
    p.add_argument("--expires", metavar="PERIOD")
    p.set_defaults(func=cmd_repo_rotate_root)
    p = repo_sub.add_parser("resign", help="new versions and expiry of targets, snapshot, ts")
    p.add_argument("dir")
    p.add_argument("--keys", required=True)
    p.add_argument("--expires", metavar="PERIOD")
    p.set_defaults(func=cmd_repo_resign)
    p = sub.add_parser("publish", help="verify a bundle and sign it into a repository")
    p.add_argument("bundle")
    p.add_argument("--repo", required=True, help="the repository folder")
    p.add_argument("--keys", required=True, help="its key folder")
    p.add_argument("--vehicle-class", default="default")
    p.add_argument("--expires", metavar="PERIOD", help="of targets, snapshot, timestamp")
    p.set_defaults(func=cmd_publish)
    p = sub.add_parser("fetch", help="on the vehicle: fetch, check and install the newest")
    p.add_argument("--repo", required=True, help="the repository's base URL")
    p.add_argument("--root", required=True, help="the root.json the vehicle trusts")
    p.add_argument("--state", required=True, help="the vehicle's install folder")
    p.add_argument("--vehicle-class", required=True)
    p.set_defaults(func=cmd_fetch)

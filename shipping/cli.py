"""`turbo-curves repo|publish|fetch`: the shipping subcommands (docs/shipping.md).

`add_shipping_commands` adds them to turbo-curves' subparsers; bad input raises
ShippingInputError (a CurvesInputError: one line, exit 2, nothing written), and a fetch the
repository refuses exits 1 with the installed bundle left in use. Ctrl-C exits 130 and
SIGTERM 143 (formats.cli), each with one line saying what is there.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import sys
from collections.abc import Callable, Sequence
from datetime import timedelta
from typing import Any

from formats.cli import EXIT_INTERRUPTED, EXIT_TERMINATED, Terminated
from shipping.fetcher import REQUEST_TIMEOUT_S
from shipping.repository import (
    ROLES,
    ShippingInputError,
    init,
    parse_period,
    publish,
    resign,
    rotate_root,
)
from shipping.vehicle import DEFAULT_TIMEOUT_S, Fetched, FetchRefused, fetch, in_use

PROG = "turbo-curves"
EXIT_REFUSED = 1
FETCH_EXITS = f"""exit status:
  0    installed the newest bundle of the class, or it was already current
  {EXIT_REFUSED}    refused: the repository was unreachable, too slow (--timeout), or failed
       verification; the installed bundle stays in use
  2    bad input (one line on stderr; nothing written)
  {EXIT_INTERRUPTED}  interrupted (Ctrl-C or SIGTERM); the installed bundle stays in use"""
CLASS_HELP = (
    "the vehicle class: one path segment of 1-64 letters, digits, '.', '_', '-'; a vehicle "
    "installs the newest bundle published for its class"
)
Command = Callable[[argparse.Namespace], int]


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


def _interrupts(says: Callable[[argparse.Namespace], str]) -> Callable[[Command], Command]:
    """Ctrl-C or SIGTERM in the command: one line, what `says` reports (or what the interrupted
    library call said it left), exit 130 or 143 (formats.cli)."""

    def wrap(command: Command) -> Command:
        @functools.wraps(command)
        def run(args: argparse.Namespace) -> int:
            try:
                return command(args)
            except KeyboardInterrupt as exc:
                print(f"{PROG}: interrupted: {str(exc) or says(args)}", file=sys.stderr)
                return EXIT_TERMINATED if isinstance(exc, Terminated) else EXIT_INTERRUPTED

        return run

    return wrap


def _nothing(args: argparse.Namespace) -> str:
    return "nothing was written"


@_interrupts(_nothing)
def cmd_repo_init(args: argparse.Namespace) -> int:
    keys: dict[str, list[str]] = {}
    for item in args.key:
        for role, path in _role_items([item], "--key").items():
            keys.setdefault(role, []).append(path)
    expires = {r: parse_period(p) for r, p in _role_items(args.expires, "--expires").items()}
    root = init(args.dir, args.keys, _thresholds(args.threshold), expires, keys)
    print(f"initialised {args.dir} (keys in {args.keys}); provision vehicles with {root}")
    return 0


@_interrupts(_nothing)
def cmd_repo_rotate_root(args: argparse.Namespace) -> int:
    threshold = None if args.threshold is None else _thresholds([f"root={args.threshold}"])["root"]
    version = rotate_root(args.dir, args.keys, threshold, _period(args.expires))
    print(f"{args.dir}: root version {version}, signed by the old and the new root keys")
    return 0


@_interrupts(_nothing)
def cmd_repo_resign(args: argparse.Namespace) -> int:
    version = resign(args.dir, args.keys, _period(args.expires))
    print(f"{args.dir}: re-signed targets version {version}, snapshot and timestamp")
    return 0


@_interrupts(_nothing)
def cmd_publish(args: argparse.Namespace) -> int:
    published = publish(
        args.bundle, args.repo, args.keys, args.vehicle_class, _period(args.expires)
    )
    print(
        f"published {args.bundle} as {published.target} "
        f"(bundle {published.custom['bundle_id'][:16]}, sequence {published.custom['sequence']})"
    )
    return 0


def _in_use(state: str) -> dict[str, Any] | None:
    found = in_use(state)
    if found is None:
        return None
    return {
        "link": found.link,
        "bundle_id": found.record.bundle_id,
        "sequence": found.record.sequence,
    }


def _stays(args: argparse.Namespace) -> str:
    found = _in_use(args.state)
    if found is None:
        return "no installed bundle can be used"
    return f"installed bundle {found['bundle_id'][:16]} ({found['link']}) stays in use"


def _timeout(text: str) -> float:
    try:
        seconds = float(text)
    except ValueError:
        seconds = math.nan
    if not (math.isfinite(seconds) and seconds > 0):
        raise ShippingInputError(f"--timeout {text!r} is not a positive number of seconds")
    return seconds


def _fetched(result: Fetched) -> dict[str, Any]:
    """`fetch --json` of a fetch that succeeded (docs/shipping.md, "fetch --json")."""
    return {
        "status": result.status,
        "target": result.target,
        "bundle_id": result.custom["bundle_id"],
        "sequence": result.custom["sequence"],
        "seconds": round(result.seconds, 3),
        "repaired": result.repaired,
        "quarantined": [{"path": p, "moved_to": q} for p, q in result.quarantined],
    }


@_interrupts(_stays)
def cmd_fetch(args: argparse.Namespace) -> int:
    timeout = _timeout(args.timeout)
    try:
        result = fetch(args.repo, args.root, args.state, args.vehicle_class, timeout_s=timeout)
    except FetchRefused as exc:
        if args.json:
            print(
                json.dumps({"status": "refused", "reason": str(exc), "in_use": _in_use(args.state)})
            )
        print(f"{PROG}: fetch refused: {exc}; {_stays(args)}", file=sys.stderr)
        return EXIT_REFUSED
    for path, moved in result.quarantined:
        print(
            f"{PROG}: warning: {path} was not written by fetch: moved to {moved}", file=sys.stderr
        )
    if result.repaired is not None:
        print(
            f"{PROG}: warning: the installed bundle was damaged ({result.repaired}): reinstalled",
            file=sys.stderr,
        )
    if args.json:
        print(json.dumps(_fetched(result)))
        return 0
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
    p.add_argument(
        "--threshold",
        action="append",
        default=[],
        metavar="ROLE=N",
        help=f"the role ({', '.join(ROLES)}) gets N keys and needs N signatures (default 1; "
        "repeatable)",
    )
    p.add_argument(
        "--expires",
        action="append",
        default=[],
        metavar="ROLE=PERIOD",
        help="how long the role's metadata stays valid once signed: N then s, m, h, d or w "
        "(defaults: root 365d, targets 90d, snapshot 30d, timestamp 7d; repeatable)",
    )
    p.add_argument(
        "--key",
        action="append",
        default=[],
        metavar="ROLE=PEM",
        help="use this unencrypted PEM private key for the role (copied into --keys) instead "
        "of a new ed25519 one; repeatable",
    )
    p.set_defaults(func=cmd_repo_init)
    p = repo_sub.add_parser("rotate-root", help="new root keys, signed by the old and new ones")
    p.add_argument("dir")
    p.add_argument("--keys", required=True)
    p.add_argument(
        "--threshold", help="how many new root keys must sign, at least 1 (default: as before)"
    )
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
    p.add_argument("--vehicle-class", default="default", help=f"{CLASS_HELP} (default: default)")
    p.add_argument("--expires", metavar="PERIOD", help="of targets, snapshot, timestamp")
    p.set_defaults(func=cmd_publish)
    p = sub.add_parser(
        "fetch",
        help="on the vehicle: fetch, check and install the newest",
        epilog=FETCH_EXITS,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--repo", required=True, help="the repository's base URL")
    p.add_argument("--root", required=True, help="the root.json the vehicle trusts")
    p.add_argument("--state", required=True, help="the vehicle's install folder")
    p.add_argument("--vehicle-class", required=True, help=CLASS_HELP)
    p.add_argument(
        "--timeout",
        default=str(DEFAULT_TIMEOUT_S),
        metavar="SECONDS",
        help=f"the whole fetch ends within it, refused if it is not done (default "
        f"{DEFAULT_TIMEOUT_S:g}); each request also waits at most {REQUEST_TIMEOUT_S:g} s "
        "for data",
    )
    p.add_argument("--json", action="store_true", help="print the outcome as one JSON object")
    p.set_defaults(func=cmd_fetch)

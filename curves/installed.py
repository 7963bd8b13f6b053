"""The bundle a vehicle runs: the install `current` names, or `previous` when `current` fails
a check, with the reason (`Bundle.install_note`); docs/shipping.md, "Loading on the vehicle".

Each load checks, for each install it considers, that the file is what the signed targets
metadata says (formats.state.check_install: length and SHA-256, the record agreeing, links
inside the state folder), that it loads (`Bundle.load`: every member's digest), and that it
can allocate (`cannot_allocate`): a bundle that cannot is never preferred over one that can.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path

from curves.bundle import Bundle
from curves.errors import BundleError
from formats.errors import FormatError
from formats.state import InstallRecord, check_install, installed_folder, read_install_record

PROBE_MBPS = 1e6
"""The bandwidth of the test allocation: 1 Tbit/s, far above what a fleet's top steps sum to
(48 cameras: about 33 Gbit/s), so it reaches the top of every staircase; the other end is
0 Mbit/s (every service on-vehicle)."""


def cannot_allocate(bundle: Bundle) -> str | None:
    """Why the bundle cannot allocate, or None. `Bundle.load` has checked that each service has
    steps at every grid RTT and that every step is finite; here allocations at 0 and PROBE_MBPS
    at the first and last grid RTT must give an optimum with a finite utility for every
    service (preparing those two RTTs, which later allocations there reuse)."""
    if not bundle.services or not bundle.rtt_grid_ms:
        return "it has no services or no RTT grid"
    for rtt in sorted({bundle.rtt_grid_ms[0], bundle.rtt_grid_ms[-1]}):
        for mbps in (0.0, PROBE_MBPS):
            try:
                allocation = bundle.allocate(mbps, rtt)
            except Exception as exc:  # whatever a broken bundle raises: it cannot allocate
                return f"allocating {mbps:g} Mbit/s at {rtt:g} ms raised {type(exc).__name__}"
            if allocation.fallback is not None:
                return f"allocating {mbps:g} Mbit/s at {rtt:g} ms fell back ({allocation.fallback})"
            values = [allocation.utility, *(c.utility for c in allocation.services)]
            if len(allocation.services) != len(bundle.services) or not all(
                math.isfinite(v) for v in values
            ):
                return f"allocating {mbps:g} Mbit/s at {rtt:g} ms gave a utility that is not finite"
    return None


def _checked(state: Path, link: str) -> tuple[Bundle, InstallRecord] | str:
    """The install `link` names, loaded, and its record; or why it cannot be used."""
    try:
        file, record = check_install(state, link)
        bundle = Bundle.load(file)
    except (FormatError, BundleError) as exc:
        return str(exc)
    problem = cannot_allocate(bundle)
    if problem is not None:
        return f"{file}: cannot allocate: {problem}"
    return bundle, record


def _sequence(state: Path, link: str) -> int | None:
    """The sequence the record of `link` gives (no file checks: only to compare)."""
    try:
        return read_install_record(installed_folder(state, link)).sequence
    except FormatError:
        return None


@dataclass(frozen=True)
class Installed:
    """The install a vehicle uses: which link, the loaded bundle, its record, and what was
    noticed about the installs (None when nothing)."""

    link: str
    bundle: Bundle
    record: InstallRecord
    note: str | None = None


def choose_installed(state_dir: str | Path) -> Installed:
    """`current`, when it passes every check and is not older than `previous` (fetch always
    installs the newest, so a `current` with a lower sequence was relinked by hand); else
    `previous`, when it passes them, noting why `current` was not used. BundleError (one
    line, both reasons) when neither can be used."""
    state = Path(state_dir)
    current = _checked(state, "current")
    if isinstance(current, str):
        reason = current
    else:
        newer = _sequence(state, "previous")
        if newer is None or newer <= current[1].sequence:
            return Installed("current", *current)
        reason = (
            f"{state / 'current'} is sequence {current[1].sequence}, older than previous "
            f"(sequence {newer}): not the order fetch installs in"
        )
    previous = _checked(state, "previous")
    if not isinstance(previous, str):
        return Installed("previous", *previous, f"using previous: {reason}")
    if not isinstance(current, str):  # older than previous, but previous cannot be used
        return Installed("current", *current, f"using current: {reason}; previous: {previous}")
    raise BundleError(
        f"{state}: no installed bundle can be used (current: {reason}; previous: {previous})"
    )


def load_installed(state_dir: str | Path) -> Bundle:
    """The bundle `choose_installed` chooses, with its note as `install_note`."""
    chosen = choose_installed(state_dir)
    if chosen.note is None:
        return chosen.bundle
    return replace(chosen.bundle, install_note=chosen.note)

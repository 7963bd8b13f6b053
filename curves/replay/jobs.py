"""Running many (trace, policy) replays: in this process, in `jobs` worker processes, or as
Ray tasks on a local Ray instance (`backend="ray"`), with a progress bar (tqdm, with its
ETA) on a terminal. Every job is independent and deterministic, so the logs are the same
whichever way they ran; they come back in job order.
"""

from __future__ import annotations

import multiprocessing
from collections.abc import Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from typing import Any

from curves.bundle import Bundle
from curves.errors import CurvesInputError
from curves.replay.harness import Log, ReplaySettings, replay
from formats.traces import Trace

BACKENDS = ("local", "ray")


@dataclass(frozen=True)
class Job:
    """One replay: the trace (and its name in the log) and the policy."""

    trace: Trace
    name: str
    policy: str


_BUNDLES: dict[str, Bundle] = {}
"""Per worker process, the bundles it has loaded (each job names its bundle by path)."""


def _run(path: str, job: Job, rtt: Trace | None, settings: ReplaySettings) -> Log:
    """A job in a worker: the bundle is loaded (digests checked) once per process."""
    if path not in _BUNDLES:
        _BUNDLES[path] = Bundle.load(path)
    return replay(_BUNDLES[path], job.trace, rtt, settings, job.policy, job.name)


def run_jobs(
    bundle: Bundle,
    jobs: Sequence[Job],
    rtt: Trace | None,
    settings: ReplaySettings,
    workers: int = 1,
    backend: str = "local",
    progress: bool = True,
) -> list[Log]:
    """Every job's log, in job order. With `workers` 1 and the local backend the jobs run here
    on `bundle`; otherwise each worker loads the bundle from `bundle.path`."""
    if backend not in BACKENDS:
        raise CurvesInputError(f"unknown backend {backend!r}: use {', '.join(BACKENDS)}")
    if workers < 1:
        raise CurvesInputError(f"--jobs must be at least 1, got {workers}")
    from tqdm import tqdm

    logs: dict[int, Log] = {}
    with tqdm(
        total=len(jobs), desc="replays", unit="replay", disable=None if progress else True
    ) as bar:
        for i, log in _completed(bundle, jobs, rtt, settings, workers, backend):
            logs[i] = log
            bar.update(1)
    return [logs[i] for i in range(len(jobs))]


def _completed(
    bundle: Bundle,
    jobs: Sequence[Job],
    rtt: Trace | None,
    settings: ReplaySettings,
    workers: int,
    backend: str,
) -> Iterator[tuple[int, Log]]:
    if backend == "ray":
        yield from _ray(bundle.path, jobs, rtt, settings, workers)
    elif workers == 1:
        for i, job in enumerate(jobs):
            yield i, replay(bundle, job.trace, rtt, settings, job.policy, job.name)
    else:
        # spawn: a fork of a process running pyarrow's threads may deadlock
        context = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=workers, mp_context=context) as pool:
            futures = {
                pool.submit(_run, bundle.path, job, rtt, settings): i for i, job in enumerate(jobs)
            }
            for future in as_completed(futures):
                yield futures[future], future.result()


def _ray(
    path: str, jobs: Sequence[Job], rtt: Trace | None, settings: ReplaySettings, workers: int
) -> Iterator[tuple[int, Log]]:
    """The jobs as Ray tasks on a local instance of `workers` CPUs (no dashboard), shut down
    after."""
    import ray

    ray.init(address="local", num_cpus=workers, include_dashboard=False, log_to_driver=False)
    try:
        task: Any = ray.remote(_run)
        pending = {task.remote(path, job, rtt, settings): i for i, job in enumerate(jobs)}
        waiting = list(pending)
        while waiting:
            done, waiting = ray.wait(waiting, num_returns=1)
            yield pending[done[0]], ray.get(done[0])
    finally:
        ray.shutdown()

"""Trace-driven replay (`turbo-curves replay`, docs/replay-format.md): any allocator, with a
bundle, over network traces.

The pieces, one module each: traces are read by `formats.traces`; `link` repeats them and
cuts them into allocation periods; `estimators` say what the past implies about the link;
`policies` turn an observation into a decision; `transport` is the fluid link, a pure
function of the trace and what is sent; `harness` holds the clock and writes the log;
`metrics` summarise the log afterwards; `jobs` run many replays in parallel; `api` ties
them together:

    from curves.replay.api import read_traces, run
    from curves.replay.harness import ReplaySettings
    result = run(bundle, read_traces(["drive.csv"]), ReplaySettings(rtt_ms=20.0))
    result.summary["policies"]["turbo"]["mean_accuracy"]
"""

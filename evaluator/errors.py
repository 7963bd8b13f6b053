"""The one error type of the evaluator: bad input, reported on one line (CLI exit 2)."""


class EvalInputError(ValueError):
    """Input the evaluator refuses (dataset, detections, shards, tables); names the file."""

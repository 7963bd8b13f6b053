"""`turbo-eval`: measured accuracy of each configuration's data path on labelled frames."""

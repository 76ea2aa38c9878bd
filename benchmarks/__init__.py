"""`ropotter bench NAME`: each module measures ours and a reference side by side in one run.

A module has `add_arguments(parser)` (optional) and `run(args) -> dict`; the dict is printed as one
JSON object with `--json`, else as a table. Ratios, not absolute times, are what carry between machines.
"""

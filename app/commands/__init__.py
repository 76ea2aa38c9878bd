"""One module per `ropotter` subcommand: `add_arguments(parser)` and `run(args) -> int`.

Modules import heavy dependencies inside `run` so that `ropotter --help` stays fast.
"""

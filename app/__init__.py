"""RoPotter web glue and command line: thin layers over ropotter_core."""

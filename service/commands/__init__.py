"""Subcommands of the `hybrid-predict` command line, one module each."""

"""The daemon, the wire schema, Rerun logging and the command line."""

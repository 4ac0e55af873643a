"""Subcommands of the mgncs command line."""

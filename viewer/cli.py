"""The `msbot` subcommands of the viewer package."""


def register(sub):
    """Add this package's subcommands to the msbot parser."""

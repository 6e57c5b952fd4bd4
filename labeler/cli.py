"""The `msbot` subcommands of the labeler package."""


def register(sub):
    """Add this package's subcommands to the msbot parser."""

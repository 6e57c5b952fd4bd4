"""The `msbot` subcommands of the trainer package."""


def register(sub):
    """Add this package's subcommands to the msbot parser."""

"""Errors a user can act on. The CLI prints them as one line and exits with code 2."""


class UserError(Exception):
    """Bad input: a file, a field or an argument the user can fix."""


class SpecError(UserError):
    """A task spec that does not validate."""


class EpisodeError(UserError):
    """An episode file that cannot be read as asked."""


class CatalogError(UserError):
    """A catalog operation that was refused."""


class StaleRevision(CatalogError):
    """A label save based on a revision that is no longer the newest."""

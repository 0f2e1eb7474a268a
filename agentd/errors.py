"""Errors of the command line shared by its modules.

Kept apart from :mod:`agentd.cli` so that ``python -m agentd.cli`` (where the running
module is ``__main__``) and the modules it imports agree on one class object.
"""


class UsageError(Exception):
    """A mistake on the command line; printed as one line, exit status 2."""

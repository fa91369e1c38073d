"""The one error type a user can act on: a bad argument, file or setting.

Library modules (the Zenoh session options, the commands' helpers) raise it
with a message that names what was wrong and where; the command line prints
it without a traceback and exits 2.
"""

from __future__ import annotations


class UserError(Exception):
    """A bad argument or input the user can fix."""

"""The one error type the command line shows as a line of text.

`UserError` is what a user can act on: a bad argument, an input that cannot be read, an output folder that holds
something else, a cluster that refuses this client. Its message names the item and the reason. The CLI catches it
once, for every command, and prints `error: <message>`; anything else is a bug and ends in a traceback. Each stage
derives its own errors from it, so a caller can still catch one stage's errors alone.
"""

from __future__ import annotations


class UserError(Exception):
    """An error the user can fix; the message is the one line to print."""

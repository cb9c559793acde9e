"""Errors about what the user gave us (a file, a key, a checkpoint), as opposed to bugs.

The command line prints these as one message and exits non-zero, without a traceback.
"""


class UserInputError(ValueError):
    """Bad user input: the message names the bad value, why it is bad, and the fix."""

"""User-facing errors: the CLI prints these as one line, without a traceback."""


class UserError(Exception):
    """Bad input from the user: a missing file, a wrong key, dtype or shape, an unknown name.

    The message must name the file, key or field and say what was expected.
    """


class GroundTruthUnavailable(UserError):
    """A feature needs per-frame ground truth (the `gt/` group) that this data does not carry."""

"""User-facing errors: the CLI prints these as one line, without a traceback."""


class UserError(Exception):
    """Bad input from the user: a missing file, a wrong key, dtype or shape, an unknown name.

    The message must name the file, key or field and say what was expected.
    """


class GroundTruthUnavailable(UserError):
    """A feature needs per-frame ground truth (the `gt/` group) that this data does not carry."""


def check_number(where: str, value, *, low: float | None = None, high: float | None = None,
                 low_open: bool = False, high_open: bool = False, integer: bool = False) -> None:
    """Raise UserError naming `where` unless `value` is a finite number in the given range.

    low/high bound the range (None: unbounded); *_open makes that end exclusive (lr > 0: low=0,
    low_open=True). NaN and +-inf are refused everywhere: they parse as floats but no option means them.
    """
    import math

    if isinstance(value, bool) or not isinstance(value, (int, float)) or (integer and not float(value).is_integer()):
        raise UserError(f"{where}: expected {'an integer' if integer else 'a number'}, got {value!r}")
    if not math.isfinite(value):
        raise UserError(f"{where}: expected a finite number, got {value}")
    below = low is not None and (value <= low if low_open else value < low)
    above = high is not None and (value >= high if high_open else value > high)
    if below or above:
        lo = "" if low is None else f"{'(' if low_open else '['}{low:g}"
        hi = "" if high is None else f"{high:g}{')' if high_open else ']'}"
        want = (f"a value in {lo}, {hi}" if low is not None and high is not None
                else f"a value {'>' if low_open else '>='} {low:g}" if low is not None
                else f"a value {'<' if high_open else '<='} {high:g}")
        raise UserError(f"{where}: expected {want}, got {value:g}")

"""The exceptions hairgi raises. Each message names the file, prim and attribute."""


class HairGIError(Exception):
    """Base of every error hairgi raises on purpose."""


class InputError(HairGIError):
    """The input stage or the arguments are not usable (exit code 2)."""


class StrictError(HairGIError):
    """``strict=True`` and the input had problems that were otherwise skipped (exit code 1)."""

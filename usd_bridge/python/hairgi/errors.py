"""The exceptions hairgi raises. Each message names the file, prim and attribute."""


class HairGIError(Exception):
    """Base of every error hairgi raises on purpose."""


class InputError(HairGIError):
    """The input stage or the arguments are not usable (exit code 2)."""


class StrictError(HairGIError):
    """``strict=True`` and the input had problems that were otherwise skipped (exit code 1)."""


class Interrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM arrived during a command-line run (``signum``).

    A ``KeyboardInterrupt`` (not a ``HairGIError``: the input is not at fault),
    so that the same ``finally`` clauses that remove temporary files run for
    both. The command line exits ``128 + signum`` (130, 143)."""

    def __init__(self, signum):
        super().__init__(signum)
        self.signum = signum

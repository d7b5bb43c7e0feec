"""The one exception type for user mistakes: the CLI prints its message on one line and exits with status 2."""


class UserError(Exception):
    """A mistake in the user's input (a config key, a file, a value); the message names it and what is allowed."""


class DivergenceError(RuntimeError):
    """Training produced NaN/Inf or an exploding residual; the message names the iteration."""


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised like Ctrl-C so that every ``finally`` (temporary files, the worker process) runs."""

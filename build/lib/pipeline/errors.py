"""User-facing errors: each is printed as one line by the CLI, with a non-zero exit."""


class PipelineError(Exception):
    """A problem the user can fix (bad manifest, missing artifact, busy lock, ...)."""

    exit_code = 2


class CheckFailed(PipelineError):
    """A stage's declared consistency check did not hold; nothing was published."""

    exit_code = 3


class StaleInput(PipelineError):
    """An upstream artifact needed by `--only` is missing or stale."""

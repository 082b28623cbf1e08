"""Errors that mapsam raises for bad input, so the CLI can print them without a traceback."""


class InputError(ValueError):
    """Input data or a setting is wrong; the message names the file or value and the problem."""


class ScenesFailed(Exception):
    """Some scenes of a command failed while the others finished; ``errors`` maps each failed
    scene's name to its error. The finished scenes' outputs are kept, so a re-run resumes."""

    def __init__(self, errors: dict[str, str], total: int) -> None:
        self.errors = errors
        lines = "".join(f"\n  {name}: {error}" for name, error in errors.items())
        super().__init__(
            f"{len(errors)} of {total} scenes failed (the others finished; a re-run resumes "
            f"them from their caches):{lines}"
        )

"""The one exception type that user-facing code raises for bad input."""


class InputError(ValueError):
    """Bad user input (a file, a field, a value out of range).

    The message names the problem in one line; the CLI prints it and exits with code 2.
    """


def first_line(e: BaseException, limit: int = 200) -> str:
    """The first line of an exception's message (at most ``limit`` characters), or its type's name
    where it has none: a library's error, quoted inside a one-line ``InputError``."""
    text = str(e).strip()
    return text.splitlines()[0][:limit] if text else type(e).__name__


class NobodyInView(InputError):
    """No person in a picture: the examiner's mask is empty or too small (``oneshot.person``).

    The live system stores no pair and gives no answer for such a frame (``oneshot.agents``).
    """

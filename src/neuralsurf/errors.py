"""The one error type a user sees: a single actionable line, exit code 2."""

from __future__ import annotations

from pathlib import Path


class NeuralsurfError(Exception):
    """Bad input or an unrecoverable condition the user can act on.

    The CLI prints ``neuralsurf: <message>`` and exits with code 2; the message must name the
    file and the problem, e.g. ``cannot read image 'x.png' (frame 12 of transforms.json):
    file is empty``.
    """

    exit_code = 2


def where(path: Path | str, detail: str | None = None) -> str:
    """Format a file reference for an error message: ``'path' (detail)``."""
    text = f"'{path}'"
    return f"{text} ({detail})" if detail else text

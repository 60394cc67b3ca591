"""The project's error base class: every domain error derives from it.

The CLI maps a :class:`PhysheadError` (and only it, besides the few standard errors it names) to
one line on stderr and exit code 2; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations


class PhysheadError(Exception):
    """A user-facing error: bad input, a refused output folder, a failed stage. Its message names
    the file, the key or element, and what is allowed."""

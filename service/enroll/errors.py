"""Errors of enrolment: bad input that leaves nothing to enrol."""

from __future__ import annotations


class EnrollError(Exception):
    """Nothing could be enrolled (no depth, an empty recording, a box outside the image, …).

    The message is one line that names the problem and what to do.
    """

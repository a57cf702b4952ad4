"""Robot ids people can read: NFC, no control, format (zero-width, bidi) or separator characters, no
leading or trailing whitespace.

Authorisation compares ids exactly, so `amr-1` and `amr-1\\u200b` are different robots; but operators read
ids in `token list`, dashboards and logs, where those two look the same and a newline forges a line. So both
admissions and token creation refuse any id that does not survive being read aloud.
"""

from __future__ import annotations

import unicodedata

from app.errors import InvalidInput

# Cc control, Cf format (zero-width, bidi embeddings/isolates/marks, BOM), Cs surrogates, Co private use,
# Cn unassigned, Zl/Zp line and paragraph separators.
_REFUSED_CATEGORIES = {"Cc", "Cf", "Cs", "Co", "Cn", "Zl", "Zp"}


def problem(robot_id: str) -> str | None:
    """Why `robot_id` is refused, or None when it is acceptable."""
    if robot_id != robot_id.strip():
        return "must not start or end with whitespace"
    if unicodedata.normalize("NFC", robot_id) != robot_id:
        return "must be in Unicode normalisation form NFC"
    for i, ch in enumerate(robot_id):
        cat = unicodedata.category(ch)
        if cat in _REFUSED_CATEGORIES or (cat == "Zs" and ch != " "):
            return f"must not contain U+{ord(ch):04X} ({cat} character) at position {i}"
    return None


def check(robot_id: str, field: str = "robot_id") -> str:
    """`robot_id` unchanged, or InvalidInput naming `field` and the offending character."""
    why = problem(robot_id)
    if why is not None:
        raise InvalidInput(f"robot_id {why}", field=field)
    return robot_id


def pydantic_check(robot_id: str) -> str:
    """The same check as a pydantic validator (ValueError becomes a 422 naming the field)."""
    why = problem(robot_id)
    if why is not None:
        raise ValueError(why)
    return robot_id

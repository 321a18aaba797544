"""Narration cleaning and readable taxonomy names."""

from __future__ import annotations

import functools
import re

_TAG = re.compile(r"^#\s*([CcOo])(?![A-Za-z])\s*")
_SUBJECT_C = re.compile(r"^[Cc]\s+")
_UNSURE = re.compile(r"#\s*unsure\b", re.IGNORECASE)
_SPACE = re.compile(r"\s+")


def clean_narration(text: str | None) -> tuple[str | None, str | None]:
    """Return (caption, actor) for an Ego4D narration.

    `#C C opens a bag` -> ("opens a bag", "camera_wearer"): the `#C` tag and the camera wearer's `C` subject go, as in
    the MPI reference. `#O man X hands the cup to C` -> ("man X hands the cup to C", "other"): someone else acts, so
    the subject stays. `#unsure` (an object the narrator could not name) becomes "something". Whitespace runs become
    one space; leading/trailing space and trailing periods go. An empty result is None.
    """
    if text is None:
        return None, None
    t = text.strip()
    actor = None
    m = _TAG.match(t)
    if m:
        actor = "camera_wearer" if m.group(1) in "Cc" else "other"
        t = t[m.end() :]
        if actor == "camera_wearer":
            t = _SUBJECT_C.sub("", t)
    t = _UNSURE.sub("something", t)
    t = _SPACE.sub(" ", t).strip().rstrip(".").strip()
    return (t or None), actor


@functools.lru_cache(maxsize=1 << 12)  # a taxonomy has a few hundred names, read on every box
def readable(taxonomy: str | None) -> str | None:
    """`take_(pick,_grab,_get)` -> `take`; `paper_bag` -> `paper bag`."""
    if not taxonomy:
        return None
    head = taxonomy.split("_(", 1)[0]
    out = _SPACE.sub(" ", head.replace("_", " ")).strip()
    return out or None

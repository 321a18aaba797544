"""Narration cleaning, readable taxonomy names, and the rule for what text a dataset may hold (`printable`)."""

from __future__ import annotations

import functools
import re
import unicodedata

_TAG = re.compile(r"^#\s*([CcOo])(?![A-Za-z])\s*")
_SUBJECT_C = re.compile(r"^[Cc]\s+")
_UNSURE = re.compile(r"#\s*unsure\b", re.IGNORECASE)
_SPACE = re.compile(r"\s+")
# ECMA-48 sequences, removed whole: CSI (ESC [ or C1 CSI, parameters, intermediates, final byte), OSC / DCS / SOS /
# PM / APC strings up to their terminator (BEL or ST) or the end, and the two-character ESC sequences
_ESCAPE = re.compile(r"(?:\x1b\[|\x9b)[0-?]*[ -/]*[@-~]?"
                     r"|(?:\x1b[\]PX^_]|[\x90\x98\x9d\x9e\x9f])[^\x07\x1b\x9c]*(?:\x07|\x1b\\|\x9c)?"
                     r"|\x1b[ -~]?")
_KEPT = frozenset("\t\n\r")


def printable(text: str) -> str:
    """`text` without what drives a terminal or a viewer or hides from a reader: escape sequences (`\\x1b[2J`,
    `\\x1b]0;title\\x07`, ...) removed whole, then every other control character (Unicode Cc: NUL, BEL, BS, DEL,
    C1) and format character (Cf: zero-width spaces and joiners, bidi overrides, BOM) except tab, line feed and
    carriage return, which are text. The rule for every text field of a record (`records.Text` refuses the rest);
    captions are then also made one line (`clean_narration`, `autolabel.captions.clean_caption`)."""
    if text.isprintable():  # the common case, at C speed
        return text
    text = _ESCAPE.sub("", text)
    return "".join(c for c in text if c in _KEPT or unicodedata.category(c) not in ("Cc", "Cf"))


def clean_narration(text: str | None) -> tuple[str | None, str | None]:
    """Return (caption, actor) for an Ego4D narration.

    `#C C opens a bag` -> ("opens a bag", "camera_wearer"): the `#C` tag and the camera wearer's `C` subject go, as in
    the MPI reference. `#O man X hands the cup to C` -> ("man X hands the cup to C", "other"): someone else acts, so
    the subject stays. `#unsure` (an object the narrator could not name) becomes "something". Escape sequences and
    control characters go (`printable`); whitespace runs, line breaks included, become one space; leading/trailing
    space and trailing periods go. An empty result is None.
    """
    if text is None:
        return None, None
    t = printable(text).strip()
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
    head = printable(taxonomy).split("_(", 1)[0]
    out = _SPACE.sub(" ", head.replace("_", " ")).strip()
    return out or None

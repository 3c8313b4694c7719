"""How answers are written, for the question generator and its judges (`vqa/`): boxes as text, the
relation words, when a box matches, and the index at the end of an object's name ("cover1" is
cover 1). The text head writes answers as ordinary tokens and needs none of it."""

from __future__ import annotations

import functools
import re

BOX_IOU = 0.5  # a predicted box matches when its IoU with the true one is at least this
RELATION_WORDS = ("left", "right", "above", "below")  # the answers of left_right, then above_below

_TRAILING_DIGITS = re.compile(r"^(.*?)(\d+)$")


def format_box(box) -> str:
    """A box (x0, y0, x1, y1) in pixels as its answer text, "[x0, y0, x1, y1]"."""
    return "[" + ", ".join(str(int(v)) for v in box) + "]"


@functools.lru_cache(maxsize=4096)
def split_index(name: str) -> tuple[str, int | None]:
    """("cover", 1) for "cover1"; (name, None) for a name without a trailing number."""
    m = _TRAILING_DIGITS.match(name)
    return (m.group(1), int(m.group(2))) if m and m.group(1) else (name, None)

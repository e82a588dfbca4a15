"""View specifications and their baseline geometry (DMS paper, Sec. 3 and Table 1).

A view is produced from a *source* camera (``left`` at position 0, ``right`` at position 1) by
asking the generator to move "to left" or "to right"; upscaling the source by ``rescale`` X
before sampling and resizing the result back moves by 1/X of the baseline instead of a full one.

**Contract** (docs/DESIGN.md): ``position = base(source) + sign(prompt) / rescale``;
a left pixel ``(x, y)`` is seen by the view at position ``s`` at ``(x - s * d, y)``.
Real views have no prompt: ``l`` is at 0 and ``r`` at 1.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Literal

Source = Literal["left", "right"]
Prompt = Literal["to left", "to right"]

BASE: dict[str, float] = {"left": 0.0, "right": 1.0}
SIGN: dict[str, float] = {"to left": -1.0, "to right": 1.0}
PROMPTS: tuple[str, str] = ("to left", "to right")


@dataclass(frozen=True)
class ViewSpec:
    """One view: real (``prompt is None``) or generated from ``source`` with ``prompt`` at X."""

    name: str
    source: Source
    prompt: Prompt | None = None
    rescale: float = 1.0

    def __post_init__(self) -> None:
        if self.source not in BASE:
            raise ValueError(f"view {self.name!r}: source must be 'left' or 'right'")
        if self.prompt is not None and self.prompt not in SIGN:
            raise ValueError(f"view {self.name!r}: prompt must be 'to left' or 'to right'")
        if not (self.rescale >= 1.0 and math.isfinite(self.rescale)):
            raise ValueError(f"view {self.name!r}: rescale must be >= 1, got {self.rescale}")
        if self.prompt is None and self.rescale != 1.0:
            raise ValueError(f"view {self.name!r}: a real view cannot be rescaled")

    @property
    def position(self) -> float:
        """Baseline position s (left = 0, right = 1)."""
        if self.prompt is None:
            return BASE[self.source]
        return BASE[self.source] + SIGN[self.prompt] / self.rescale

    @property
    def is_generated(self) -> bool:
        return self.prompt is not None


# The paper's views (Table 1 and Sec. 4.4). Names t13/t23 match the synthetic set's columns.
L = ViewSpec("l", "left")
R = ViewSpec("r", "right")
LL = ViewSpec("ll", "left", "to left", 1.0)
R_HAT = ViewSpec("r_hat", "left", "to right", 1.0)
L_HAT = ViewSpec("l_hat", "right", "to left", 1.0)
RR = ViewSpec("rr", "right", "to right", 1.0)
C = ViewSpec("c", "left", "to right", 2.0)
T13 = ViewSpec("t13", "left", "to right", 3.0)
T23 = ViewSpec("t23", "left", "to right", 1.5)

STANDARD: dict[str, ViewSpec] = {v.name: v for v in (L, R, LL, R_HAT, L_HAT, RR, C, T13, T23)}
ALIASES = {"left": "l", "right": "r", "center": "c", "centre": "c", "lhat": "l_hat",
           "rhat": "r_hat", "l̂": "l_hat", "r̂": "r_hat", "1/3": "t13", "2/3": "t23"}

_POS_RE = re.compile(r"^(?:s=|p)?(-?\d+(?:\.\d*)?|-?\.\d+)$")
_X_RE = re.compile(r"^x(\d+(?:\.\d*)?)$")  # "x1.5" = left, to right, rescale 1.5


def position_name(position: float) -> str:
    return f"p{position:+.4f}".replace("+", "")


def view_at(position: float, name: str | None = None) -> ViewSpec:
    """A view at an arbitrary baseline position in [-1, 2].

    Positions in [-1, 0) come from the left view "to left", (0, 1] from the left view
    "to right" (as the paper's 1/3 and 2/3 views), (1, 2] from the right view "to right".
    ``0`` and ``1`` are the real views.
    """
    s = float(position)
    if s in (0.0, 1.0):
        return L if s == 0.0 else R
    if not -1.0 <= s <= 2.0:
        raise ValueError(f"position {s} is outside [-1, 2]: the generator moves at most one baseline")
    if s < 0:
        spec = ViewSpec(name or position_name(s), "left", "to left", -1.0 / s)
    elif s <= 1:
        spec = ViewSpec(name or position_name(s), "left", "to right", 1.0 / s)
    else:
        spec = ViewSpec(name or position_name(s), "right", "to right", 1.0 / (s - 1.0))
    for std in STANDARD.values():  # prefer the standard name for the same recipe
        if (std.source, std.prompt) == (spec.source, spec.prompt) and math.isclose(
            std.rescale, spec.rescale, rel_tol=1e-9
        ) and name is None:
            return std
    return spec


def get_view(name: str) -> ViewSpec:
    """Parse one view name: a standard name, an alias, ``p0.75``/``0.75``/``s=0.75``, or ``x1.5``."""
    key = name.strip()
    key = ALIASES.get(key.lower(), key)
    if key in STANDARD:
        return STANDARD[key]
    if m := _X_RE.match(key.lower()):
        return view_at(1.0 / float(m.group(1)))
    if m := _POS_RE.match(key):
        return view_at(float(m.group(1)))
    known = ", ".join(STANDARD)
    raise ValueError(
        f"unknown view {name!r}: use one of {known}, a position like 0.75 / p0.75, or x1.5"
    )


def parse_views(text: str | Iterable[str]) -> list[ViewSpec]:
    """``"r,ll,rr,c"`` -> ViewSpecs in the given order, without duplicates."""
    items = text.split(",") if isinstance(text, str) else list(text)
    out: list[ViewSpec] = []
    for item in items:
        if not str(item).strip():
            continue
        spec = get_view(str(item))
        if spec not in out:
            out.append(spec)
    if not out:
        raise ValueError(f"no views in {text!r}")
    return out

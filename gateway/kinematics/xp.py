"""The two number namespaces the kinematic layer's formulas are written against: math for one pose, numpy for N.

Each formula is written once, as `xp.sqrt(...)`, `xp.arccos(...)`, ... with `xp = namespace(inputs)`: plain
Python floats in (the gateway's one pose per cycle) run on `math` and builtins, with no numpy scalar on the
way (each numpy call on a float costs about 1 us); any array in (offline paths, the tests) runs on numpy.
SCALAR has numpy's names and numpy's NaN behaviour where it matters: clip and maximum pass a NaN through
as numpy does. Its domain errors differ: math raises ValueError (e.g. sqrt of a negative number)
where numpy returns NaN, so the formulas clamp or guard their arguments explicitly instead of relying on it.
"""

from __future__ import annotations

import math
from types import SimpleNamespace
from typing import Any

import numpy as np


def _clip(value: float, lo: float, hi: float) -> float:
    """numpy.clip for one float: NaN stays NaN."""
    return lo if value < lo else hi if value > hi else value


def _maximum(a: float, b: float) -> float:
    """numpy.maximum for two floats: NaN in either gives NaN."""
    return a if (a >= b or a != a) else b


SCALAR = SimpleNamespace(sqrt=math.sqrt, cos=math.cos, sin=math.sin, arccos=math.acos, arctan2=math.atan2,
                         clip=_clip, maximum=_maximum, all=bool)
"""One pose: math and builtins under numpy's names."""

ARRAY = SimpleNamespace(sqrt=np.sqrt, cos=np.cos, sin=np.sin, arccos=np.arccos, arctan2=np.arctan2,
                        clip=np.clip, maximum=np.maximum, all=np.all)
"""N samples: numpy itself."""


def namespace(*values: Any) -> SimpleNamespace:
    """SCALAR when every value is a plain number (float, int, bool, numpy.float64), ARRAY otherwise."""
    for v in values:
        if not isinstance(v, (float, int)):
            return ARRAY
    return SCALAR

"""Spinal level names, their order and region, for human and porcine spines.

Names run cranial to caudal: ``C1``-``C7``, ``T1``-``T17``, ``L1``-``L7``, ``S1``. A human spine
has T1-T12 and L1-L5 (a sixth lumbar or a thirteenth thoracic vertebra in a few per cent, as
VerSe labels them); the pig's has 14-17 thoracic and 5-7 lumbar levels (most often 15-16 and
6: Busscher et al., Eur Spine J 2010; Dath et al., Eur Spine J 2007), so both use one order.
A level's region sets the planner's shortest acceptable screw (the length rule in
:mod:`navigation.planning.sizing`) and the published medial angle the plan's notes compare with
(:data:`PUBLISHED_HUMAN`); nothing else in the planner depends on the level.
"""

from __future__ import annotations

import re

from common.errors import InputError

REGIONS = {"C": "cervical", "T": "thoracic", "L": "lumbar", "S": "sacral"}
COUNTS = {"C": 7, "T": 17, "L": 7, "S": 1}


def all_levels() -> tuple[str, ...]:
    """Every level name this product knows, cranial to caudal."""
    return tuple(f"{p}{k + 1}" for p in "CTLS" for k in range(COUNTS[p]))


def region_of(name: str) -> str | None:
    """``cervical``, ``thoracic``, ``lumbar`` or ``sacral`` for a level name (``"T11"``,
    ``"L3 left"``, ``"pig s2 L4"``: the last word that is a level counts), else None."""
    for word in reversed(str(name).split()):
        m = re.fullmatch(r"([CTLS])(\d{1,2})", word.strip().upper())
        if m and 1 <= int(m.group(2)) <= COUNTS[m.group(1)]:
            return REGIONS[m.group(1)]
    return None


def level_index(name: str) -> int:
    """Position of a level in the cranial-to-caudal order.

    Raises
    ------
    InputError
        Not a level name.
    """
    levels = all_levels()
    key = str(name).strip().upper()
    if key not in levels:
        raise InputError("level", "name", "a level such as T11 or L3", repr(name))
    return levels.index(key)


def parse_range(text: str, present: list[str], source: str = "--levels") -> list[str]:
    """The levels of ``present`` (names, any order) that ``text`` selects, cranial to caudal:
    ``"all"``, one level (``"L3"``), a range (``"T10-L5"``) or a comma list (``"T12,L1"``).

    Raises
    ------
    InputError
        A name that is not a level, a range that runs backwards, or a level not present.
    """
    ordered = sorted(present, key=level_index)
    if text.strip().lower() == "all":
        return ordered
    chosen: list[str] = []
    for part in [p.strip() for p in text.split(",") if p.strip()]:
        ends = [e.strip().upper() for e in part.split("-")]
        if len(ends) not in (1, 2) or not all(re.fullmatch(r"[CTLS]\d{1,2}", e) for e in ends):
            raise InputError(source, "levels", "all, a level, or a range such as T10-L5", part)
        try:
            first, last = level_index(ends[0]), level_index(ends[-1])
        except InputError:
            raise InputError(
                source, "levels", "level names such as T1-T17, L1-L7", repr(part)
            ) from None
        if last < first:
            raise InputError(source, "levels", "a cranial-to-caudal range such as T10-L5", part)
        wanted = [n for n in ordered if first <= level_index(n) <= last]
        missing = [e for e in dict.fromkeys(ends) if e not in ordered]
        if missing:
            raise InputError(
                source,
                "levels",
                f"levels present in the label map ({', '.join(ordered) or 'none'})",
                f"{', '.join(missing)} not present",
            )
        chosen += [n for n in wanted if n not in chosen]
    if not chosen:
        raise InputError(source, "levels", "at least one level", repr(text))
    return sorted(chosen, key=level_index)


# The published human pedicle per level: transverse (medial) angle mean and range (deg, positive
# converging), isthmus width (mm) and the pedicle axis's length to the anterior cortex (mm).
# Thoracic after Ebraheim et al., Spine 1997;22:233-238 and Zindrick et al., Spine
# 1987;12:160-166, lumbar after Zindrick 1987. The stored library holds these papers' abstracts,
# not their tables: the values are the project's reading of the published trends (the angle
# falling from T1 to T12 and rising through the lumbar spine to about 30 deg at L5, the width
# narrowest at T4-T6 and growing to 18 mm at L5), the range about two standard deviations.
# Check a value against the paper before citing it as the paper's.
PUBLISHED_HUMAN = {  # level: (medial mean, (from, to), width mm, axis length mm)
    "T1": (27.0, (15.0, 40.0), 7.9, 30.0),
    "T2": (22.0, (10.0, 35.0), 7.0, 33.0),
    "T3": (17.0, (8.0, 28.0), 5.6, 35.0),
    "T4": (14.0, (5.0, 25.0), 4.7, 36.0),
    "T5": (12.0, (4.0, 22.0), 4.5, 37.0),
    "T6": (11.0, (4.0, 20.0), 5.2, 38.0),
    "T7": (10.0, (3.0, 20.0), 5.3, 39.0),
    "T8": (9.0, (2.0, 18.0), 5.9, 40.0),
    "T9": (8.0, (2.0, 17.0), 6.1, 41.0),
    "T10": (7.0, (0.0, 15.0), 6.3, 42.0),
    "T11": (6.0, (0.0, 14.0), 7.8, 43.0),
    "T12": (6.0, (0.0, 14.0), 7.1, 44.0),
    "L1": (11.0, (5.0, 20.0), 8.7, 45.0),
    "L2": (12.0, (5.0, 20.0), 8.9, 46.0),
    "L3": (14.0, (6.0, 22.0), 10.3, 47.0),
    "L4": (18.0, (8.0, 28.0), 12.9, 48.0),
    "L5": (30.0, (15.0, 40.0), 18.0, 48.0),
}
PUBLISHED_SOURCE = {"T": "Ebraheim 1997 / Zindrick 1987", "L": "Zindrick 1987"}


def published_medial_deg(name: str) -> tuple[float, tuple[float, float], str] | None:
    """The published human medial angle of a level (mean, range, source; deg), from the last
    word of ``name`` that is a level (``"L3 left"``); None for a level not tabled."""
    for word in reversed(str(name).split()):
        key = word.strip().upper()
        if key in PUBLISHED_HUMAN:
            mean, span, _, _ = PUBLISHED_HUMAN[key]
            return mean, span, PUBLISHED_SOURCE[key[0]]
    return None

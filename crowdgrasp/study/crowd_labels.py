"""How crowd participants write labels: a seeded noise model over each object's plain name.

The paper's participants typed free text, so one object arrives as "apple", "Apple", "apples",
"red apple" and "aple". ``CrowdLabeller.label(name)`` turns the object a bot believes it holds into
such a label. Each label is, with these probabilities (``NOISE``):

- ``clean``: the plain name ("apple");
- ``case``: capitalised or shouted, stray spaces ("Apple ", "APPLE");
- ``plural``: an English plural ("apples", "boxes");
- ``synonym``: another word people use for it ("red apple", "fruit");
- ``typo``: one keyboard slip (a letter dropped, doubled, swapped with the next, or replaced by a key beside it);
- ``wrong``: another object's name (a careless or mistaken participant);
- ``empty``: no label at all (the participant skipped the prompt).

The same seed gives the same labels in the same order.
"""

from __future__ import annotations

import random
from dataclasses import dataclass

# the simulated PR2's objects (robot_bridge/config.py DEFAULT_OBJECTS) as people name them
PLAIN_NAMES: dict[str, str] = {
    "plastic_apple": "apple",
    "plastic_orange": "orange",
    "plastic_lemon": "lemon",
    "plastic_banana": "banana",
    "soap": "soap",
    "glue_1": "glue stick",
    "suger_1": "sugar box",
    "large_marker": "marker",
    "remote_controller_1": "remote",
    "correction_fluid": "correction fluid",
}

SYNONYMS: dict[str, tuple[str, ...]] = {
    "apple": ("red apple", "fruit"),
    "orange": ("mandarin", "fruit"),
    "lemon": ("yellow lemon", "lime"),
    "banana": ("yellow banana", "fruit"),
    "soap": ("soap bar", "bar of soap"),
    "glue stick": ("glue", "gluestick"),
    "sugar box": ("sugar", "box"),
    "marker": ("pen", "felt tip"),
    "remote": ("remote control", "tv remote"),
    "correction fluid": ("tipp-ex", "white out"),
}

NOISE: dict[str, float] = {"clean": 0.52, "case": 0.1, "plural": 0.1, "synonym": 0.1, "typo": 0.1, "wrong": 0.04,
                           "empty": 0.04}

# neighbouring keys on a QWERTY keyboard, for replacement typos
KEY_NEIGHBOURS = {
    "a": "qsz", "b": "vgn", "c": "xdv", "d": "sfe", "e": "wrd", "f": "dgr", "g": "fht", "h": "gjy", "i": "uok",
    "j": "hku", "k": "jli", "l": "ko", "m": "nj", "n": "bmh", "o": "ipl", "p": "o", "q": "wa", "r": "etf",
    "s": "adw", "t": "ryg", "u": "yij", "v": "cbf", "w": "qes", "x": "zcs", "y": "tuh", "z": "xa",
}


def plural(name: str) -> str:
    """The English plural of the last word ("glue stick" -> "glue sticks", "box" -> "boxes")."""
    if name.endswith(("s", "x", "ch", "sh")):
        return name + "es"
    if name.endswith("y") and name[-2:-1] not in "aeiou":
        return name[:-1] + "ies"
    return name + "s"


def typo(name: str, rng: random.Random) -> str:
    """One slip of the fingers somewhere inside a word (never the first letter: people notice those)."""
    positions = [i for i, c in enumerate(name) if c.isalpha() and i > 0]
    if not positions:
        return name
    i = rng.choice(positions)
    kind = rng.choice(("drop", "double", "swap", "neighbour"))
    if kind == "drop":
        return name[:i] + name[i + 1:]
    if kind == "double":
        return name[:i] + name[i] + name[i:]
    if kind == "swap" and i + 1 < len(name) and name[i + 1].isalpha() and name[i + 1] != name[i]:
        return name[:i] + name[i + 1] + name[i] + name[i + 2:]
    return name[:i] + rng.choice(KEY_NEIGHBOURS.get(name[i], name[i])) + name[i + 1:]


@dataclass(frozen=True)
class CrowdLabel:
    text: str  # what the participant typed; "" when they skipped
    kind: str  # a key of NOISE
    meant: str  # the plain name of the object the participant believed they held


class CrowdLabeller:
    """One participant's labelling habits: a seeded draw from ``NOISE`` per label."""

    def __init__(self, seed: int, noise: dict[str, float] | None = None) -> None:
        self.rng = random.Random(seed)
        self.noise = noise or NOISE

    def label(self, name: str) -> CrowdLabel:
        kinds, weights = zip(*self.noise.items())
        kind = self.rng.choices(kinds, weights)[0]
        return CrowdLabel(self._write(name, kind), kind, name)

    def _write(self, name: str, kind: str) -> str:
        rng = self.rng
        if kind == "case":
            return rng.choice((name.capitalize(), name.upper(), f" {name} ", name.title()))
        if kind == "plural":
            return plural(name)
        if kind == "synonym":
            return rng.choice(SYNONYMS.get(name, (name,)))
        if kind == "typo":
            return typo(name, rng)
        if kind == "wrong":
            return rng.choice([other for other in SYNONYMS if other != name])
        if kind == "empty":
            return ""
        return name

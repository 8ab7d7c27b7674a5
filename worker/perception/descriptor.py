"""A cheap global descriptor of a segmented view, for the recognition shortlist.

Three parts, each invariant to the cloud's frame:

- colour: a 2-D histogram of chromaticity ``(r, g) / (r + g + b)`` (8×8 bins), a hue × saturation
  histogram (12×4 bins), both insensitive to brightness changes, and an 8-bin histogram of
  brightness ``(r + g + b) / 3`` (kept, weighted 0: lighting changes make it unreliable);
- shape: the D2 shape distribution (histogram of distances between random point pairs, 16 bins
  up to 0.4 m);
- size: the view's diameter.

:func:`descriptor_distance` combines Hellinger distances of the histograms with the absolute log
ratio of the diameters.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .cloud import Cloud
from .metrics import diameter

CHROMA_BINS = 8
BRIGHT_BINS = 8
D2_BINS = 16
D2_MAX_M = 0.4
D2_PAIRS = 4000
HUE_BINS, SAT_BINS = 12, 4
#: Chosen by nearest-neighbour accuracy on the tuning objects only (worker.datasets.TUNING_OBJECTS).
WEIGHTS = {"chroma": 0.5, "hue_sat": 0.5, "bright": 0.0, "d2": 1.0, "size": 0.5}


@dataclass(frozen=True)
class Descriptor:
    chroma: np.ndarray
    bright: np.ndarray
    d2: np.ndarray
    diameter: float
    hue_sat: np.ndarray

    def to_dict(self) -> dict:
        return {"chroma": self.chroma.tolist(), "bright": self.bright.tolist(), "d2": self.d2.tolist(),
                "diameter": self.diameter, "hue_sat": self.hue_sat.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> Descriptor:
        return cls(np.asarray(d["chroma"]), np.asarray(d["bright"]), np.asarray(d["d2"]), float(d["diameter"]),
                   np.asarray(d["hue_sat"]))


def hue_saturation_histogram(colors: np.ndarray) -> np.ndarray:
    """Normalised 12×4 histogram of HSV hue and saturation."""
    mx, mn = colors.max(axis=1), colors.min(axis=1)
    d = mx - mn + 1e-9
    r, g, b = colors.T
    hue = np.where(mx == r, ((g - b) / d) % 6, np.where(mx == g, (b - r) / d + 2, (r - g) / d + 4)) / 6
    sat = d / (mx + 1e-9)
    h, _, _ = np.histogram2d(hue, np.clip(sat, 0, 1), bins=[HUE_BINS, SAT_BINS], range=[[0, 1], [0, 1]])
    return _norm(h.ravel())


def _norm(h: np.ndarray) -> np.ndarray:
    s = h.sum()
    return h / s if s > 0 else np.full_like(h, 1.0 / h.size, dtype=np.float64)


def describe(cloud: Cloud, seed: int = 0) -> Descriptor:
    """The descriptor of one (downsampled) view."""
    pts = cloud.points
    if cloud.colors is not None:
        c = cloud.colors
        s = c.sum(axis=1)
        ok = s > 0.05
        chroma = c[ok, :2] / s[ok, None]
        ch, _, _ = np.histogram2d(chroma[:, 0], chroma[:, 1], bins=CHROMA_BINS, range=[[0, 1], [0, 1]])
        br, _ = np.histogram(s / 3.0, bins=BRIGHT_BINS, range=(0, 1))
        ch, br = _norm(ch.ravel()), _norm(br.astype(np.float64))
        hs = hue_saturation_histogram(c)
    else:
        ch = np.full(CHROMA_BINS * CHROMA_BINS, 1.0 / CHROMA_BINS ** 2)
        br = np.full(BRIGHT_BINS, 1.0 / BRIGHT_BINS)
        hs = np.full(HUE_BINS * SAT_BINS, 1.0 / (HUE_BINS * SAT_BINS))
    rng = np.random.default_rng(seed)
    i = rng.integers(0, len(pts), D2_PAIRS)
    j = rng.integers(0, len(pts), D2_PAIRS)
    d = np.linalg.norm(pts[i] - pts[j], axis=1)
    d2, _ = np.histogram(np.minimum(d, D2_MAX_M - 1e-9), bins=D2_BINS, range=(0, D2_MAX_M))
    return Descriptor(ch, br, _norm(d2.astype(np.float64)), diameter(pts), hs)


def _hellinger(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(max(0.0, 1.0 - np.sqrt(a * b).sum())))


def descriptor_distance(a: Descriptor, b: Descriptor) -> float:
    """Weighted sum of histogram Hellinger distances and the log diameter ratio (0 = identical)."""
    size = abs(np.log(max(a.diameter, 1e-4) / max(b.diameter, 1e-4)))
    return (WEIGHTS["chroma"] * _hellinger(a.chroma, b.chroma) + WEIGHTS["hue_sat"] * _hellinger(a.hue_sat, b.hue_sat)
            + WEIGHTS["bright"] * _hellinger(a.bright, b.bright) + WEIGHTS["d2"] * _hellinger(a.d2, b.d2)
            + WEIGHTS["size"] * float(size))


class DescriptorTable:
    """Many descriptors stacked for one-pass distances (the recognition index's first stage).

    :func:`descriptor_distance` against every row at once: a Hellinger distance is
    ``sqrt(1 − √a·√b)``, so with the rows' square-rooted histograms stacked in matrices each
    histogram term is one matrix–vector product, and the whole table costs a few products
    instead of a Python call per descriptor (tens of thousands of models stay in milliseconds).
    ``groups[i]`` says which entry (a model) row ``i`` belongs to; rows of a group are contiguous.
    """

    def __init__(self, groups: list[list[Descriptor]]) -> None:
        rows = [d for g in groups for d in g]
        self.size = len(groups)
        #: first row of each group, for the per-group minimum (np.minimum.reduceat)
        self.starts = np.cumsum([0] + [len(g) for g in groups[:-1]]).astype(np.intp) if groups else np.zeros(0, np.intp)
        self.empty = np.array([len(g) == 0 for g in groups], dtype=bool)
        self.roots = {part: (np.sqrt(np.array([getattr(d, part) for d in rows], dtype=np.float64)) if rows
                             else np.zeros((0, 1)))
                      for part in ("chroma", "hue_sat", "bright", "d2")}
        self.log_diameter = np.log(np.maximum(np.array([d.diameter for d in rows], dtype=np.float64), 1e-4))

    def row_distances(self, query: Descriptor) -> np.ndarray:
        """:func:`descriptor_distance` from ``query`` to every row."""
        total = WEIGHTS["size"] * np.abs(self.log_diameter - np.log(max(query.diameter, 1e-4)))
        for part, roots in self.roots.items():
            if WEIGHTS[part] == 0 or roots.shape[0] == 0:
                continue
            overlap = roots @ np.sqrt(np.asarray(getattr(query, part), dtype=np.float64))
            total = total + WEIGHTS[part] * np.sqrt(np.maximum(0.0, 1.0 - overlap))
        return total

    def distances(self, query: Descriptor) -> np.ndarray:
        """Per group, the smallest distance from ``query`` to its rows (inf for a group without rows)."""
        out = np.full(self.size, np.inf)
        if self.log_diameter.size == 0:
            return out
        rows = self.row_distances(query)
        nonempty = ~self.empty
        out[nonempty] = np.minimum.reduceat(rows, self.starts[nonempty])
        return out

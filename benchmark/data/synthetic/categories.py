"""Raw object categories of the synthetic scenes and their NYU40 mapping (ScanNet's label tsv).

Like ScanNet, label images store *raw* category ids; ``scannetv2-labels.combined.tsv`` maps them
to NYU40. Several raw categories share an NYU40 class ("office chair", "armchair" and "chair"
are all chair = 5) and some map to 0 (unlabeled), so a reader that skips the mapping is wrong.
"""

from __future__ import annotations

import csv
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from scenecl.benchmark.files import atomic_open
from scenecl.mapping.nyu40 import NAMES, class_id

# raw id, raw category, NYU40 class name ("" = unlabeled, NYU40 id 0). Ids are our own.
RAW_CATEGORIES: tuple[tuple[int, str, str], ...] = (
    (1, "wall", "wall"),
    (2, "chair", "chair"),
    (3, "floor", "floor"),
    (4, "table", "table"),
    (5, "door", "door"),
    (6, "couch", "sofa"),
    (7, "cabinet", "cabinet"),
    (8, "shelf", "shelves"),
    (9, "desk", "desk"),
    (10, "office chair", "chair"),
    (11, "bed", "bed"),
    (12, "pillow", "pillow"),
    (13, "cushion", "pillow"),
    (14, "picture", "picture"),
    (15, "window", "window"),
    (16, "bookshelf", "bookshelf"),
    (17, "monitor", "television"),
    (18, "tv", "television"),
    (19, "curtain", "curtain"),
    (20, "book", "books"),
    (21, "armchair", "chair"),
    (22, "coffee table", "table"),
    (23, "box", "box"),
    (24, "kitchen cabinet", "cabinet"),
    (25, "lamp", "lamp"),
    (26, "ceiling", "ceiling"),
    (27, "counter", "counter"),
    (28, "nightstand", "night stand"),
    (29, "dresser", "dresser"),
    (30, "rug", "floor mat"),
    (31, "whiteboard", "whiteboard"),
    (32, "poster", "picture"),
    (33, "plant", "otherprop"),
    (34, "cup", "otherprop"),
    (35, "radiator", "otherfurniture"),
    (36, "ceiling light", ""),
    (37, "power outlet", ""),
    (38, "dining table", "table"),
    (39, "storage bin", "box"),
)

RAW_ID: dict[str, int] = {name: rid for rid, name, _ in RAW_CATEGORIES}
NYU40_OF_RAW: dict[int, int] = {rid: class_id(nyu) if nyu else 0 for rid, _, nyu in RAW_CATEGORIES}
TSV_COLUMNS = ("id", "raw_category", "category", "count", "nyu40id", "nyu40class")


def raw_id(category: str) -> int:
    try:
        return RAW_ID[category]
    except KeyError:
        raise KeyError(f"unknown raw category {category!r}; add it to RAW_CATEGORIES") from None


def nyu40_lookup() -> np.ndarray:
    """Table raw id → NYU40 id (what the tsv says, without reading it)."""
    lut = np.zeros(max(RAW_ID.values()) + 1, np.int64)
    for raw, nyu in NYU40_OF_RAW.items():
        lut[raw] = nyu
    return lut


def write_label_tsv(path: str | Path, counts: Mapping[int, int] | None = None) -> None:
    """Write the tsv: one row per raw category; ``count`` = instances in the data set."""
    counts = counts or {}
    with atomic_open(path, newline="") as f:
        w = csv.writer(f, delimiter="\t", lineterminator="\n")
        w.writerow(TSV_COLUMNS)
        for rid, name, _ in RAW_CATEGORIES:
            nyu = NYU40_OF_RAW[rid]
            w.writerow([rid, name, name, counts.get(rid, 0), nyu, NAMES[nyu] if nyu else ""])

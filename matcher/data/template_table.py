"""The multi-bank template table: every template row of several banks as flat arrays.

One table for training (positive pairs, validation) and evaluation (search results to poses):
row ``i`` of the table is row ``row[i]`` of ``banks[bank[i]]``, in bank order.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from template_bank import Bank


@dataclass
class TemplateTable:
    """Per-row data of every template of the given banks (rows across banks, in bank order)."""

    banks: list[Bank]
    bank: np.ndarray
    row: np.ndarray
    obj: np.ndarray
    view_dir: np.ndarray
    R_m2c: np.ndarray
    t_m2c: np.ndarray
    K: np.ndarray
    inplane_deg: np.ndarray
    symmetry: dict = field(default_factory=dict)
    names: dict = field(default_factory=dict)
    diameter_mm: dict = field(default_factory=dict)  # obj id -> the objects table's diameter

    @classmethod
    def build(cls, banks: list[Bank]) -> TemplateTable:
        cols = {k: [] for k in ("bank", "row", "obj", "view_dir", "R_m2c", "t_m2c", "K",
                                "inplane_deg")}
        symmetry, names, diameter = {}, {}, {}
        for b, bank in enumerate(banks):
            n = len(bank)
            cols["bank"].append(np.full(n, b, np.int64))
            cols["row"].append(np.arange(n, dtype=np.int64))
            cols["obj"].append(bank.read("obj_id").astype(np.int64))
            for k in ("view_dir", "R_m2c", "t_m2c", "K"):
                cols[k].append(bank.read(k))
            cols["inplane_deg"].append(bank.read("inplane_deg").astype(np.float64))
            for o in bank.objects:
                symmetry.setdefault(o.obj_id, o.symmetry)
                names.setdefault(o.obj_id, o.name)
                diameter.setdefault(o.obj_id, o.diameter_mm)
        shapes = {"view_dir": (0, 3), "R_m2c": (0, 3, 3), "t_m2c": (0, 3), "K": (0, 3, 3)}
        cat = {k: np.concatenate(v) if v else np.zeros(shapes.get(k, (0,)))
               for k, v in cols.items()}
        for k in ("bank", "row", "obj"):
            cat[k] = cat[k].astype(np.int64)
        return cls(list(banks), symmetry=symmetry, names=names, diameter_mm=diameter, **cat)

    def __len__(self) -> int:
        return len(self.row)

    def select(self, obj_ids) -> np.ndarray:
        """Table rows of the given objects."""
        return np.flatnonzero(np.isin(self.obj, list(obj_ids)))

    def image(self, i: int, name: str = "rgb") -> np.ndarray:
        return self.banks[self.bank[i]].read(name, int(self.row[i]))

"""One object to render (``MeshSource``): where its mesh comes from, its units and BOP info."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path


@dataclass
class MeshSource:
    """One object to render.

    ``path`` is the mesh file (None for built-ins), ``builtin`` the built-in name (or None),
    ``units`` the requested unit (one of :data:`UNITS`), ``info`` the models_info.json entry
    (diameter in mm, symmetries) or {}.
    """

    obj_id: int
    name: str
    path: Path | None = None
    builtin: str | None = None
    units: str = "auto"
    info: dict = field(default_factory=dict)
    recenter: bool = False  # re-centre this mesh even without --recenter (training objects)
    mm_per_unit: float = 0.0  # > 0: the file's scale in mm per unit, instead of ``units``
    # training objects: the material to give the mesh (``materials.appearance_material``);
    # {} keeps the file's own colours / texture, else the grey default
    appearance: dict = field(default_factory=dict)

    @property
    def label(self) -> str:
        """How messages name the object: ``obj 6 (cat, /path/obj_000006.ply)``."""
        where = self.path if self.path is not None else f"builtin:{self.builtin}"
        return f"obj {self.obj_id} ({self.name}, {where})"

    @property
    def symmetry(self) -> dict:
        keys = ("symmetries_continuous", "symmetries_discrete")
        return {k: self.info[k] for k in keys if self.info.get(k)}

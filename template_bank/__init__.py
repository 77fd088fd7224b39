"""template_bank: the HDF5 contract between the renderer, the matcher and teams sharing banks.

Imports only numpy and h5py. The file format is defined in ``SCHEMA.md`` (beside this file); the
geometry the format relies on (viewpoints, poses, crops, pose errors) lives in ``sphere``,
``poses``, ``crops`` and ``pose_error``.

Paired entry points: ``save_bank`` / ``load_bank`` (whole banks), ``BankWriter`` / ``Bank``
(streaming), ``save_features`` / ``load_features``; ``validate_bank`` / ``check_bank``;
``merge_banks``. Command line: ``python -m template_bank {validate,info,merge} ...``.
"""

from __future__ import annotations

__version__ = "0.1.0"

from .exceptions import (  # noqa: E402
    BankError,
    IncompleteBankError,
    NotABankError,
    SchemaVersionError,
    ValidationError,
)
from .features import FeatureSet, FeatureWriter, save_features  # noqa: E402
from .header import check_header  # noqa: E402
from .lock import LockedError  # noqa: E402
from .merge import merge_banks  # noqa: E402
from .objects import ObjectInfo  # noqa: E402
from .reader import Bank, load_bank, load_features  # noqa: E402
from .schema import SCHEMA_VERSION  # noqa: E402
from .validate import check_bank, validate_bank  # noqa: E402
from .writer import BankWriter  # noqa: E402


def save_bank(path, kind: str, objects: list[ObjectInfo], rows: dict, *, config: dict,
              producer: str, optional_fields: tuple[str, ...] = (), overwrite: bool = False,
              **writer_options):
    """Write a whole bank from in-memory arrays (pair of ``load_bank``); returns its path.

    ``rows`` maps field names (``schema.FIELDS``; depth as float ``depth_mm``) to arrays with
    axis 0 = row, grouped by object.
    """
    size = tuple(rows["rgb"].shape[1:3])
    with BankWriter(path, kind, size, config=config, producer=producer,
                    optional_fields=optional_fields, overwrite=overwrite,
                    **writer_options) as writer:
        for obj in objects:
            writer.add_object(obj)
        writer.append(rows)
    return writer.path


__all__ = [
    "SCHEMA_VERSION", "Bank", "BankError", "BankWriter", "FeatureSet", "FeatureWriter",
    "IncompleteBankError", "LockedError", "NotABankError", "ObjectInfo", "SchemaVersionError",
    "ValidationError",
    "check_bank", "check_header", "load_bank", "load_features", "merge_banks", "save_bank",
    "save_features", "validate_bank",
]

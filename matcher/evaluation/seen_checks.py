"""Checks that keep an evaluation honest; their findings go to stderr and into the report.

* **seen objects**: the checkpoint records the objects that formed its training pairs
  (``pair_objects``, ``matcher.train``); an evaluated object among them is not a new object,
  and the report says so (older checkpoints that do not record them get a note instead);
* **recognition for free**: searching the templates of one object only (the all-objects
  protocol with a one-object test group) makes recognition 100 % by construction;
* **test files as training data** are refused by ``matcher.train`` (:func:`purpose_of`).
"""

from __future__ import annotations

import sys

from template_bank import Bank


def purpose_of(bank: Bank) -> str:
    """``"test"``, ``"training"`` or ``""`` (unknown) for a query set.

    ``matcher.prepare`` marks its outputs in the top-level config (``purpose``); rendered
    scenes carry it in ``config["queries"]["purpose"]`` (``scripts/render.py --test-set``).
    Files written by ``matcher.prepare`` before it marked them are real protocol test sets."""
    cfg = bank.config or {}
    purpose = cfg.get("purpose") or (cfg.get("queries") or {}).get("purpose") or ""
    if not purpose and str(bank.producer).startswith("matcher.prepare"):
        return "test"
    return str(purpose)


def trained_objects(checkpoint_config: dict) -> list[int] | None:
    """Objects of the checkpoint's training pairs; ``None`` when the checkpoint predates the
    record (then only its template banks are known)."""
    objs = checkpoint_config.get("pair_objects")
    return None if objs is None else sorted(int(o) for o in objs)


def set_warnings(label: str, query_objects, searched: list[int], known_object: bool,
                 trained: list[int] | None) -> list[str]:
    """Warnings of one query set (also printed to stderr)."""
    out = []
    if not known_object and len(searched) == 1:
        out.append(f"{label}: the search covers one object ({searched[0]}), so recognition is "
                   f"100 % by construction; search more objects (--group banks or --objects)")
    if trained is None:
        out.append(f"{label}: the checkpoint does not record its training objects (trained "
                   f"before they were logged); whether the evaluated objects are new is unknown")
    else:
        seen = sorted(set(int(o) for o in query_objects) & set(trained))
        if seen:
            out.append(f"{label}: objects {seen} formed training pairs of this checkpoint: "
                       f"their numbers are not those of new objects")
    for w in out:
        print(f"warning: {w}", file=sys.stderr)
    return out

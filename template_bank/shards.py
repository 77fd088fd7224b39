"""The shard plan of a bank, and the check that a set of shards is one whole render.

A producer that splits a job records ``config["shard"] = {"num_shards": K, "shard_index": i}``
in ``/meta/config`` (the renderer does, in both modes). The rest of the configuration must be the
same in every shard of one render, so its sha256 (:func:`shard_plan`) names the render. Without
this check, merging shard 0 of 2 gave half a bank, and shards rendered with 4 and with 16 samples
merged into one bank without a word.

Banks without a plan, or with ``num_shards == 1``, are whole banks and merge freely (e.g. banks
of different objects). Shards are grouped by (config hash, ``num_shards``); every group must hold
each index exactly once.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from .exceptions import BankError


def shard_plan(config) -> dict | None:
    """{num_shards, shard_index, config_sha256} of a bank's config, or None without a plan."""
    shard = config.get("shard") if isinstance(config, dict) else None
    if not isinstance(shard, dict):
        return None
    try:
        num, index = int(shard["num_shards"]), int(shard["shard_index"])
    except (KeyError, TypeError, ValueError):
        return None
    rest = {k: v for k, v in config.items() if k != "shard"}
    digest = hashlib.sha256(json.dumps(rest, sort_keys=True).encode()).hexdigest()
    return {"num_shards": num, "shard_index": index, "config_sha256": digest}


def _flat(value, prefix: str = "") -> dict:
    if isinstance(value, dict):
        out = {}
        for key, item in value.items():
            out.update(_flat(item, f"{prefix}{key}."))
        return out
    return {prefix[:-1]: value}


def config_difference(a: dict, b: dict) -> list[str]:
    """Dotted keys (``render.samples``) whose values differ, the shard fields left out."""
    fa, fb = _flat({k: v for k, v in a.items() if k != "shard"}), _flat(
        {k: v for k, v in b.items() if k != "shard"})
    return sorted(k for k in set(fa) | set(fb) if fa.get(k) != fb.get(k))


def shard_set_problems(paths: list[Path], configs: list) -> list[str]:
    """Why ``paths`` are not one or more complete shard sets (empty list: they are)."""
    plans = [shard_plan(c) for c in configs]
    groups: dict[tuple[str, int], list[int]] = {}
    for i, plan in enumerate(plans):
        if plan is not None and plan["num_shards"] > 1:
            groups.setdefault((plan["config_sha256"], plan["num_shards"]), []).append(i)
    problems = []
    for (digest, num), members in groups.items():
        indices = [plans[i]["shard_index"] for i in members]
        names = ", ".join(f"{paths[i]} (shard {plans[i]['shard_index']})" for i in members)
        missing = sorted(set(range(num)) - set(indices))
        twice = sorted({x for x in indices if indices.count(x) > 1})
        if missing:
            problems.append(f"incomplete shard set: {names} are of {num} shards (config "
                            f"{digest[:12]}), shard(s) {missing} are missing")
        if twice:
            problems.append(f"shard(s) {twice} of {num} given twice: {names}")
    if len(groups) > 1:
        problems += _mixed(paths, configs, plans, groups)
    return problems


def _mixed(paths, configs, plans, groups) -> list[str]:
    """Name what differs between the first shard of each group and the first group's."""
    firsts = [members[0] for members in groups.values()]
    ref = firsts[0]
    out = []
    for i in firsts[1:]:
        if plans[i]["num_shards"] != plans[ref]["num_shards"]:
            what = (f"is shard {plans[i]['shard_index']} of {plans[i]['num_shards']}, "
                    f"{paths[ref]} of {plans[ref]['num_shards']}")
        else:
            what = f"differs in {config_difference(configs[ref], configs[i])}"
        out.append(f"shards of different renders: {paths[i]} {what} from {paths[ref]} (merge "
                   f"the shards of each render on their own first)")
    return out


def check_shard_set(paths: list[Path], configs: list, allow_partial: bool = False) -> list[str]:
    """Raise ``BankError`` naming the files unless the shards are whole sets; returns the
    problems that ``allow_partial`` let through (to print and record)."""
    problems = shard_set_problems(paths, configs)
    if problems and not allow_partial:
        raise BankError("merge: " + "; ".join(problems) + " (merge every shard of one render, "
                        "or pass --allow-partial / allow_partial=True to merge them anyway)")
    return problems

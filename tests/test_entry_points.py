"""The console scripts of pyproject.toml name real functions; no path hacks in the scripts."""

from __future__ import annotations

import importlib
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_console_scripts_resolve():
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert {"template-bank", "template-render", "matcher-train", "matcher-eval"} <= set(scripts)
    for name, target in scripts.items():
        module, _, attr = target.partition(":")
        spec = importlib.util.find_spec(module)
        assert spec is not None and spec.origin.startswith(str(ROOT)), (name, target)
        source = Path(spec.origin).read_text()
        assert f"def {attr}(" in source, (name, target)


def test_no_sys_path_hacks_outside_the_blender_entry():
    allowed = {ROOT / "scripts" / "render.py"}  # Blender's own Python needs the repository root
    for folder in ("benchmarks", "scripts", "template_bank", "blender_templates", "matcher"):
        for path in (ROOT / folder).rglob("*.py"):
            if path not in allowed:
                assert "sys.path.insert" not in path.read_text(), path

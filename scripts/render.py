"""Render a template bank with Blender: thin entry point of ``blender_templates.cli``.

    python scripts/render.py --models builtin:suzanne --preset lm --size 64 --out out/demo_bank.h5
    blender --background --python scripts/render.py -- --models ... --out bank.h5

With the ``blender`` binary only the arguments after ``--`` are the script's. The repository
root is put on ``sys.path``, so nothing needs installing besides bpy (PyPI, ``pip install
.[render]``) or a Blender whose Python has numpy, h5py and OpenCV (Debian: ``apt-get install
python3-numpy python3-h5py python3-opencv``). Run ``--help`` for every option.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _script_args(argv: list[str]) -> list[str]:
    """Arguments meant for this script (after ``--`` when run by the Blender binary)."""
    if "--" in argv:
        return argv[argv.index("--") + 1:]
    return argv[1:]


def _blender_binary() -> str:
    """Path of the Blender binary running this script, or "" (bpy module or plain Python)."""
    try:
        import bpy
    except ImportError:
        return ""
    return getattr(bpy.app, "binary_path", "") or ""


# What the renderer imports besides bpy: module -> (Debian package, pip requirement); the OpenCV
# pin is pyproject.toml's (4.11+ wheels need numpy 2, bpy 5.0 pins numpy < 2).
NEEDED = {"numpy": ("python3-numpy", "numpy"), "h5py": ("python3-h5py", "h5py"),
          "cv2": ("python3-opencv", "opencv-contrib-python-headless==4.10.0.84")}


def _missing_modules() -> int:
    """Print how to install what is missing (numpy, h5py, cv2, bpy); 0 when all are there."""
    blender = _blender_binary()
    for module, (apt, pip) in NEEDED.items():
        try:
            __import__(module)
        except ImportError:
            debian = blender.startswith("/usr/bin/") or sys.executable.startswith("/usr/bin/")
            fix = (f"apt-get install {apt}" if debian
                   else f"{sys.executable} -m pip install {pip}")
            print(f"error: this Python ({sys.executable}, {sys.version.split()[0]}) has no "
                  f"{module}; install it with:\n  {fix}", file=sys.stderr)
            if blender and sys.prefix != "/usr" and blender.startswith("/usr/bin/"):
                print(f"note: {blender} is using the Python library of {sys.prefix} (the first "
                      f"python{sys.version_info[0]}.{sys.version_info[1]} on PATH, e.g. pyenv); "
                      f"run it with PATH=/usr/bin:$PATH so that it uses Debian's Python",
                      file=sys.stderr)
            return 1
    try:
        import bpy  # noqa: F401
    except ImportError:
        print(f"error: no bpy in {sys.executable}; install it with\n  {sys.executable} -m pip "
              f"install 'bpy>=5.0,<5.1'   (or: pip install .[render])\nor run inside Blender:\n"
              f"  blender --background --python scripts/render.py -- ARGS", file=sys.stderr)
        return 1
    return 0


def run() -> int:
    sys.path.insert(0, str(ROOT))
    args = _script_args(sys.argv)
    if "-h" not in args and "--help" not in args and _missing_modules():
        return 1
    from blender_templates.cli import main

    return main(args)


if __name__ == "__main__":
    code = run()
    sys.stdout.flush()
    sys.stderr.flush()
    # Inside the Blender binary a SystemExit from a --python script does not set the exit
    # status; leave immediately with the code instead.
    if "--python" in sys.argv or "-P" in sys.argv:
        os._exit(code)
    sys.exit(code)

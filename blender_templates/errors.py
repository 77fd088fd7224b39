"""Errors of ``blender_templates`` and the exit codes the command line maps them to.

``InputError``: something the user passed is unusable (missing or unsupported file, empty or
degenerate mesh, NaN vertices, implausible units, missing texture, an object out of proportion to
the crop, bad option value). It is raised before or while rendering and maps to exit code 2; the
half-written bank is removed unless it holds committed rows (then ``OUT.partial`` is kept for
``--resume``). ``RenderError``: Blender failed while rendering or reading results back (exit 1;
``OUT.partial`` is kept so that ``--resume`` can continue).
"""

from __future__ import annotations

EXIT_OK = 0
EXIT_RUNTIME = 1
EXIT_BAD_INPUT = 2


class TemplateRenderError(Exception):
    """Base class of this package's errors."""

    exit_code = EXIT_RUNTIME


class InputError(TemplateRenderError, ValueError):
    """Bad arguments or bad input files; the message names the object and the cause."""

    exit_code = EXIT_BAD_INPUT


class RenderError(TemplateRenderError, RuntimeError):
    """Blender could not render, or its output could not be read back."""

    exit_code = EXIT_RUNTIME

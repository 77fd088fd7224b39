"""Errors of ``blender_templates`` and the exit codes the command line maps them to.

``InputError``: something the user passed is unusable (missing or unsupported file, empty or
degenerate mesh, NaN vertices, implausible units, missing texture, an object out of proportion to
the crop, bad option value). It is raised before or while rendering and maps to exit code 2; the
half-written bank is removed unless it holds committed rows (then ``OUT.partial`` is kept for
``--resume``). ``RenderError``: Blender failed while rendering or reading results back (exit 1;
``OUT.partial`` is kept so that ``--resume`` can continue). The codes are the project's one
table (``template_bank.command``).
"""

from __future__ import annotations

from template_bank.command import EXIT_FAILED, EXIT_USAGE


class TemplateRenderError(Exception):
    """Base class of this package's errors."""

    exit_code = EXIT_FAILED


class InputError(TemplateRenderError, ValueError):
    """Bad arguments or bad input files; the message names the object and the cause."""

    exit_code = EXIT_USAGE


class RenderError(TemplateRenderError, RuntimeError):
    """Blender could not render, or its output could not be read back."""

    exit_code = EXIT_FAILED

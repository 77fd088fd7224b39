"""Merging a config with overrides: the one rule of the renderer and of training.

A config is a dict of defaults, every key listed (and commented) where the dict is defined
(``blender_templates.config.DEFAULT_CONFIG``,
``blender_templates.queries.config.QUERY_DEFAULTS``, ``matcher.training.config.DEFAULTS``).
:func:`merge_config` returns a deep copy of a base (the
defaults, or a config already merged) updated with overrides:

* a key that is not in the defaults is refused, every unknown key of the overrides at once,
  each with its closest known names ("did you mean ..."), then the known keys, so that a typo
  never silently falls back to a default;
* ``typed=True``: a value takes the type of its default (an integral number for an int, any
  number for a float, a list or tuple for a list) or is refused, naming the key, the expected
  type and the default; a default of ``None`` takes any value (the caller checks it).
  ``typed=False`` leaves the values to the caller's own checks (training: ``config.check``).

Both command lines layer a config the same way, :func:`layer_config`: defaults <- the JSON
object of ``--config FILE`` (:func:`read_config_file`) <- the command's own flags <-
``KEY=VALUE`` pairs (``matcher.train lr=1e-3``, the renderer's ``--set`` / ``--set-query``).
A pair's value is the JSON literal when it parses (``1e-3``, ``[12,12]``, ``true``, ``null``,
``"7"``), else the bare string (``resnet18``, ``workbench``): :func:`parse_value`. Every
error is the caller's ``error`` class and names the file or the pair.

Pure Python: template_bank stays numpy + h5py only, and both sides import it.
"""

from __future__ import annotations

import copy
import difflib
import json
from collections.abc import Iterable, Mapping
from pathlib import Path


def check_type(key: str, value, default) -> object:
    """``value`` converted to the type of ``default``; ValueError when it cannot be."""
    number = isinstance(value, int | float) and not isinstance(value, bool)
    if default is None:
        return value
    if isinstance(default, bool) and isinstance(value, bool):
        return value
    if isinstance(default, float) and number:
        return float(value)
    if isinstance(default, int) and not isinstance(default, bool) and number \
            and float(value).is_integer():
        return int(value)
    if isinstance(default, str) and isinstance(value, str):
        return value
    if isinstance(default, list) and isinstance(value, list | tuple):
        return list(value)
    if isinstance(default, dict) and isinstance(value, dict):
        return dict(value)
    raise ValueError(f"{key!r}: expected {type(default).__name__} like {default!r}, "
                     f"got {value!r}")


def unknown_keys_message(unknown, known, what: str = "config") -> str:
    """``unknown config key 'sampels' (did you mean samples?); known keys: ...``."""
    parts = []
    for key in unknown:
        near = difflib.get_close_matches(str(key), [str(k) for k in known], n=3)
        parts.append(f"{key!r}" + (f" (did you mean {', '.join(near)}?)" if near else ""))
    plural = "s" if len(parts) > 1 else ""
    return f"unknown {what} key{plural} {', '.join(parts)}; known keys: {', '.join(known)}"


def merge_config(defaults: dict, overrides: dict | None, what: str = "config",
                 error: type[Exception] = ValueError, *, base: dict | None = None,
                 typed: bool = True, source: str | None = None) -> dict:
    """A deep copy of ``base`` (default: ``defaults``) updated with ``overrides``; unknown keys
    and (``typed``) values of the wrong type raise ``error``. ``what`` names the config in the
    message, ``source`` (e.g. ``--config run.json``) where the overrides came from."""
    overrides = overrides or {}
    prefix = f"{source}: " if source else ""
    unknown = [k for k in overrides if k not in defaults]
    if unknown:
        raise error(prefix + unknown_keys_message(unknown, list(defaults), what))
    config = copy.deepcopy(defaults if base is None else base)
    for key, value in overrides.items():
        if not typed:
            config[key] = copy.deepcopy(value)
            continue
        try:
            config[key] = check_type(key, value, defaults[key])
        except ValueError as err:
            raise error(f"{prefix}{what} {err}") from None
    return config


def parse_value(text: str) -> object:
    """The value of a ``KEY=VALUE`` pair: its JSON literal when it parses, else ``text``."""
    try:
        return json.loads(text)
    except ValueError:  # json.JSONDecodeError: a bare string such as resnet18
        return text


def parse_pair(text: str, error: type[Exception] = ValueError,
               form: str = "KEY=VALUE") -> tuple[str, object]:
    """``KEY=VALUE`` -> (key without surrounding blanks, :func:`parse_value` of the value);
    ``error`` names the pair when it has no ``=`` (``form`` spells the expected shape)."""
    if "=" not in text:
        raise error(f"expected {form}, got {text!r}")
    key, value = text.split("=", 1)
    return key.strip(), parse_value(value)


def read_config_file(path: str | Path, error: type[Exception] = ValueError,
                     what: str = "settings", flag: str = "--config") -> dict:
    """The JSON object of ``FLAG PATH``; otherwise ``error`` naming the flag and the file (and
    the line and column of a JSON error). ``what`` names the object's keys in the message."""
    try:
        text = Path(path).read_text()
    except OSError as err:
        raise error(f"{flag} {path}: cannot be read ({err.strerror or err})") from err
    try:
        data = json.loads(text)
    except json.JSONDecodeError as err:
        raise error(f"{flag} {path}: not valid JSON at line {err.lineno}, column "
                    f"{err.colno}: {err.msg}") from err
    if not isinstance(data, dict):
        raise error(f"{flag} {path}: expected a JSON object of {what}, got "
                    f"{type(data).__name__}")
    return data


def layer_config(defaults: dict, from_file: Mapping | None = None,
                 pairs: Iterable[str | tuple[str, object]] = (), *,
                 flags: Mapping | None = None, what: str = "config",
                 error: type[Exception] = ValueError, typed: bool = True,
                 file_source: str | None = None, pairs_source: str | None = "command line",
                 form: str = "KEY=VALUE") -> dict:
    """Defaults <- ``from_file`` (the object of a config file, named by ``file_source``) <-
    ``flags`` (the command's own options that were given) <- ``pairs`` (``KEY=VALUE`` texts,
    or pairs already split by :func:`parse_pair`; a later pair wins), each layer merged by
    :func:`merge_config` and its errors naming where it came from."""
    config = merge_config(defaults, dict(from_file or {}), what, error, typed=typed,
                          source=file_source)
    config = merge_config(defaults, dict(flags or {}), what, error, base=config, typed=typed)
    over = dict(parse_pair(p, error, form) if isinstance(p, str) else p for p in pairs)
    return merge_config(defaults, over, what, error, base=config, typed=typed,
                        source=pairs_source)

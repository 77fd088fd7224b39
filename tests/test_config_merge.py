"""posekit.config_merge: the one config merger of the renderer and of training."""

import pytest

from posekit.config_merge import merge_config

DEFAULTS = {"samples": 0, "grey": 0.4, "lights": [{"e": 1.0}], "name": "x", "lr": None,
            "flag": False}


def test_typed_merge_converts_to_the_defaults_types_and_copies_deeply():
    cfg = merge_config(DEFAULTS, {"samples": 12.0, "grey": 1, "lights": ({"e": 2.0},)})
    assert cfg["samples"] == 12 and isinstance(cfg["samples"], int)
    assert cfg["grey"] == 1.0 and isinstance(cfg["grey"], float)
    assert cfg["lights"] == [{"e": 2.0}] and cfg["lr"] is None
    cfg["lights"][0]["e"] = 9.0
    assert DEFAULTS["lights"] == [{"e": 1.0}]  # a deep copy: the defaults never change
    assert merge_config(DEFAULTS, {"lr": "anything"})["lr"] == "anything"  # None takes any


@pytest.mark.parametrize("bad, message", [({"samples": "x"}, "'samples': expected int like 0"),
                                          ({"samples": 1.5}, "expected int"),
                                          ({"flag": 1}, "expected bool"),
                                          ({"name": 3}, "expected str")])
def test_typed_merge_refuses_wrong_types(bad, message):
    with pytest.raises(KeyError, match=message):
        merge_config(DEFAULTS, bad, error=KeyError)


def test_unknown_keys_all_named_with_hints_and_source():
    with pytest.raises(ValueError) as err:
        merge_config(DEFAULTS, {"sampels": 1, "zzz": 2, "grey": 0.1}, "render config",
                     source="--config c.json")
    text = str(err.value)
    assert text.startswith("--config c.json: unknown render config keys 'sampels' (did you "
                           "mean samples?), 'zzz'; known keys: samples, grey")


def test_untyped_merge_onto_a_base_keeps_values_as_given():
    base = merge_config(DEFAULTS, {"grey": 0.5}, typed=False)
    cfg = merge_config(DEFAULTS, {"samples": "many"}, base=base, typed=False)
    assert cfg["samples"] == "many" and cfg["grey"] == 0.5 and base["samples"] == 0

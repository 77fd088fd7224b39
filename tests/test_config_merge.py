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


def test_layering_defaults_file_flags_pairs_and_the_value_rule(tmp_path):
    from posekit.config_merge import layer_config, parse_pair, parse_value

    assert [parse_value(t) for t in ("1e-3", "[12,12]", "true", "null", '"7"', "resnet18")] == \
        [1e-3, [12, 12], True, None, "7", "resnet18"]
    assert parse_pair(" grey =0.5") == ("grey", 0.5)
    cfg = layer_config(DEFAULTS, {"samples": 2, "grey": 0.3}, ["grey=0.5", ("name", "y")],
                       flags={"samples": 3})
    assert (cfg["samples"], cfg["grey"], cfg["name"]) == (3, 0.5, "y")
    with pytest.raises(KeyError, match="expected key=value, got 'grey'"):
        layer_config(DEFAULTS, pairs=["grey"], error=KeyError, form="key=value")
    with pytest.raises(ValueError, match="^--set: unknown config key 'sampels'"):
        layer_config(DEFAULTS, pairs=["sampels=1"], pairs_source="--set")
    with pytest.raises(ValueError, match="^--config c.json: config 'samples': expected int"):
        layer_config(DEFAULTS, {"samples": "x"}, file_source="--config c.json")


def test_config_file_errors_name_the_file_and_line(tmp_path):
    from posekit.config_merge import read_config_file

    path = tmp_path / "c.json"
    with pytest.raises(KeyError, match="c.json: cannot be read"):
        read_config_file(path, KeyError)
    path.write_text('{\n  "a": 1,,\n}')
    with pytest.raises(ValueError, match="c.json: not valid JSON at line 2, column"):
        read_config_file(path)
    path.write_text("[1]")
    with pytest.raises(ValueError, match="expected a JSON object of render settings, got list"):
        read_config_file(path, what="render settings")
    path.write_text('{"a": 1}')
    assert read_config_file(path) == {"a": 1}

"""YAML input: duplicate keys and aliases are refused, 1e-6 is a number, errors name the line."""
import time

import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from phev_ocp.errors import InputError
from phev_ocp.yamlio import load_yaml_text, read_yaml_mapping


def test_a_duplicate_key_is_an_error_naming_it(tmp_path):
    f = tmp_path / "p.yaml"
    f.write_text("cycle: hdudds\nmodel: bwd\ncycle: manhattan\n")
    with pytest.raises(InputError, match=r"line 3.*duplicate key 'cycle'"):
        read_yaml_mapping(f)


def test_a_duplicate_nested_key_is_an_error():
    with pytest.raises(yaml.YAMLError, match="duplicate key 'k'"):
        load_yaml_text("a:\n  k: 1\n  k: 2\n")


def test_an_alias_bomb_is_refused_at_once():
    bomb = "a: &a [x, x, x, x, x, x, x, x, x]\n" + "".join(
        f"{c}: &{c} [*{p}, *{p}, *{p}, *{p}, *{p}, *{p}, *{p}, *{p}, *{p}]\n" for p, c in zip("abcdefgh", "bcdefghi"))
    t0 = time.perf_counter()
    with pytest.raises(yaml.YAMLError, match="alias"):
        load_yaml_text(bomb)
    assert time.perf_counter() - t0 < 1.0


def test_an_error_about_a_huge_value_is_one_short_line():
    err = InputError("f.yaml", "k", [[list(range(1000))] * 1000] * 1000, "a number")
    assert len(str(err)) < 200 and "\n" not in str(err)


@given(st.floats(allow_nan=False, allow_infinity=False, width=64))
@settings(max_examples=200, deadline=None)
def test_floats_in_exponent_form_are_numbers(x):
    assert load_yaml_text(f"v: {x:e}")["v"] == pytest.approx(float(f"{x:e}"))


@given(st.dictionaries(st.text(alphabet="abcdefgh_", min_size=1, max_size=6), st.integers(), min_size=1, max_size=6))
@settings(max_examples=100, deadline=None)
def test_distinct_keys_load_and_any_repeated_key_is_refused(d):
    text = "".join(f"{k}: {v}\n" for k, v in d.items())
    assert load_yaml_text(text) == d
    k = next(iter(d))
    with pytest.raises(yaml.YAMLError, match="duplicate key"):
        load_yaml_text(text + f"{k}: 0\n")

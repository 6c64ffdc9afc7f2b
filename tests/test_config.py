import dataclasses
from typing import Literal, Optional

import pytest

from gsrecon.core.config import ConfigError, load_config, parse_overrides, to_dict


@dataclasses.dataclass(frozen=True)
class Inner:
    radius_m: float = 1.0
    mode: Literal["a", "b"] = "a"


@dataclasses.dataclass(frozen=True)
class Outer:
    name: str = "x"
    count: int = 3
    size: tuple[float, float] = (1.0, 2.0)
    tags: tuple[str, ...] = ()
    limit: Optional[float] = None
    inner: Inner = dataclasses.field(default_factory=Inner)


def write(tmp_path, text):
    p = tmp_path / "c.yaml"
    p.write_text(text)
    return p


def test_defaults_and_values(tmp_path):
    cfg = load_config(Outer, write(tmp_path, "count: 5\nsize: [3, 4]\ninner: {radius_m: 2}\nlimit: 1.5\n"))
    assert cfg == Outer(count=5, size=(3.0, 4.0), inner=Inner(radius_m=2.0), limit=1.5)


def test_unknown_key_names_key_and_file(tmp_path):
    p = write(tmp_path, "inner: {raduis_m: 2}\n")
    with pytest.raises(ConfigError) as e:
        load_config(Outer, p)
    assert "inner.raduis_m" in str(e.value) and str(p) in str(e.value)


@pytest.mark.parametrize("text, key", [("count: 2.5\n", "count"), ("count: true\n", "count"),
                                        ("size: [1]\n", "size"), ("inner: {mode: c}\n", "inner.mode"),
                                        ("name: 3\n", "name"), ("tags: abc\n", "tags")])
def test_wrong_types_name_the_key(tmp_path, text, key):
    p = write(tmp_path, text)
    with pytest.raises(ConfigError) as e:
        load_config(Outer, p)
    assert repr(key) in str(e.value) and str(p) in str(e.value)


def test_overrides_win_over_file(tmp_path):
    p = write(tmp_path, "count: 5\n")
    cfg = load_config(Outer, p, ["count=7", "inner.mode=b", "tags=[u, v]"])
    assert cfg.count == 7 and cfg.inner.mode == "b" and cfg.tags == ("u", "v")


def test_override_syntax_error():
    with pytest.raises(ConfigError):
        parse_overrides(["count"])


def test_to_dict_round_trip(tmp_path):
    cfg = Outer(count=9, size=(5.0, 6.0), inner=Inner(mode="b"))
    import yaml

    p = write(tmp_path, yaml.safe_dump(to_dict(cfg)))
    assert load_config(Outer, p) == cfg


def test_bad_yaml_and_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(Outer, write(tmp_path, "a: [1,\n"))
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(Outer, tmp_path / "nope.yaml")

"""Targets file: parsing, validation messages, round trip."""

from __future__ import annotations

import pytest

from stvision.errors import ConfigError
from stvision.targets import load_targets, parse_targets

DEFAULT = """\
family: tag36h11
targets:
  - {name: ground, tag_id: 0, size_mm: 120, role: reference}
  - {name: table,  tag_id: 1, size_mm: 120}
  - {name: floor1, tag_id: 2, size_mm: 120}
  - {name: floor2, tag_id: 3, size_mm: 120}
"""


def test_contract_example(tmp_path) -> None:
    p = tmp_path / "targets.yaml"
    p.write_text(DEFAULT)
    cfg = load_targets(p)
    assert cfg.family == "tag36h11"
    assert cfg.names == ("ground", "table", "floor1", "floor2")
    assert cfg.reference is not None and cfg.reference.tag_id == 0
    assert [t.name for t in cfg.moving] == ["table", "floor1", "floor2"]
    assert cfg.by_name("floor2").size_mm == 120.0


def test_templates_and_scale_round_trip(tmp_path) -> None:
    data = {
        "targets": [
            {
                "name": "f1_left",
                "template": {"center_px": [148, 1904], "size_px": 48},
                "kind": "dot",
            },
            {"name": "f1_mid", "template": {"center_px": [310.5, 1904]}},
        ],
        "scale_mm_per_px": 0.25,
    }
    cfg = parse_targets(data, "x.yaml")
    assert cfg.reference is None and cfg.scale_mm_per_px == 0.25
    assert cfg.targets[0].kind == "dot" and cfg.targets[1].kind == "template"
    assert cfg.targets[1].size_px == 48
    back = load_targets(cfg.save(tmp_path / "t.yaml"))
    assert back.targets == cfg.targets and back.scale_mm_per_px == 0.25


@pytest.mark.parametrize(
    "text,match",
    [
        (DEFAULT.replace("floor2, tag_id: 3", "floor2, tag_id: 2"), "duplicate tag_id 2"),
        (DEFAULT.replace("floor2", "floor1"), "duplicate target name 'floor1'"),
        (
            DEFAULT.replace("size_mm: 120}", "size_mm: -5}", 1),
            "size_mm must be a finite number in \\(0, ",
        ),
        (DEFAULT.replace("tag36h11", "tag99"), "family 'tag99'"),
        (DEFAULT.replace(", role: reference", ""), "no reference tag"),
        (DEFAULT.replace("table,  tag_id: 1", "table, tagid: 1"), "unknown key"),
        (DEFAULT + "colour: red\n", "unknown key"),
        ("targets: []\n", "non-empty list"),
        ("family: [\n", "not valid YAML at line"),
        (DEFAULT.replace("role: reference", "role: ref"), "role must be"),
    ],
)
def test_validation_names_the_problem(tmp_path, text: str, match: str) -> None:
    p = tmp_path / "targets.yaml"
    p.write_text(text)
    with pytest.raises(ConfigError, match=match) as err:
        load_targets(p)
    assert str(p) in str(err.value)


def test_missing_file(tmp_path) -> None:
    with pytest.raises(ConfigError, match="not found"):
        load_targets(tmp_path / "nope.yaml")

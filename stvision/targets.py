"""The targets file: which tag or template is which floor, sizes, and the reference.

Format (YAML)::

    family: tag36h11
    targets:
      - {name: ground, tag_id: 0, size_mm: 120, role: reference}
      - {name: table,  tag_id: 1, size_mm: 120}
      - {name: floor1, tag_id: 2, size_mm: 120}
      - {name: f1_left, template: {center_px: [148, 1904], size_px: 48}, kind: dot}
    scale_mm_per_px: 0.5     # only for scenes without a reference tag

``size_mm`` is the edge of the tag's border square, the square whose corners the detector
reports (the outer black border of the classic families; see :mod:`stvision.tags`).
``family`` is one of :data:`stvision.tags.FAMILIES`.
Template targets name a patch of ``size_px`` pixels around ``center_px`` (OpenCV
convention, pixel centres at integers) in the first frame; ``kind: dot`` marks a dark
dot to be located by a sub-pixel blob fit instead of correlation.

Validation errors name the file and the bad key or value.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from stvision import tags
from stvision.errors import ConfigError
from stvision.tags import FAMILIES

__all__ = ["Target", "TargetsConfig", "load_targets", "parse_targets", "FAMILIES"]

_TARGET_KEYS = {"name", "tag_id", "size_mm", "role", "template", "kind"}
_TOP_KEYS = {"family", "targets", "scale_mm_per_px", "units", "description"}


@dataclass(frozen=True)
class Target:
    """One measured point.

    Attributes
    ----------
    name : str
        Unique name (``table``, ``floor1``...).
    kind : {"tag", "template", "dot"}
        How it is tracked.
    tag_id : int or None
        AprilTag ID (``kind == "tag"``).
    size_mm : float or None
        Edge of the tag's border square in mm.
    role : {"target", "reference"}
        The reference defines the world plane and stays fixed.
    center_px : tuple of float or None
        First-frame patch centre (template/dot).
    size_px : int or None
        Patch edge in pixels (template/dot).
    """

    name: str
    kind: str = "tag"
    tag_id: int | None = None
    size_mm: float | None = None
    role: str = "target"
    center_px: tuple[float, float] | None = None
    size_px: int | None = None

    @property
    def is_reference(self) -> bool:
        return self.role == "reference"


@dataclass(frozen=True)
class TargetsConfig:
    """A parsed targets file."""

    targets: tuple[Target, ...]
    family: str = "tag36h11"
    scale_mm_per_px: float | None = None
    source: str = "<targets>"
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def reference(self) -> Target | None:
        """The reference target, or None."""
        for t in self.targets:
            if t.is_reference:
                return t
        return None

    @property
    def moving(self) -> tuple[Target, ...]:
        """The targets that are measured (every target but the reference)."""
        return tuple(t for t in self.targets if not t.is_reference)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(t.name for t in self.targets)

    def by_name(self, name: str) -> Target:
        for t in self.targets:
            if t.name == name:
                return t
        raise KeyError(name)

    def to_dict(self) -> dict[str, Any]:
        """The YAML-ready mapping of this configuration (inverse of :func:`parse_targets`)."""
        out: list[dict[str, Any]] = []
        for t in self.targets:
            d: dict[str, Any] = {"name": t.name}
            if t.kind == "tag":
                d["tag_id"] = t.tag_id
                d["size_mm"] = t.size_mm
            else:
                d["template"] = {"center_px": list(t.center_px or ()), "size_px": t.size_px}
                if t.kind == "dot":
                    d["kind"] = "dot"
            if t.is_reference:
                d["role"] = "reference"
            out.append(d)
        data: dict[str, Any] = {"family": self.family, "targets": out}
        if self.scale_mm_per_px is not None:
            data["scale_mm_per_px"] = self.scale_mm_per_px
        return data

    def save(self, path: str | Path) -> Path:
        """Write the targets file as YAML (one flow mapping per target)."""
        import yaml

        path = Path(path)
        data = self.to_dict()
        lines = [f"family: {data['family']}", "targets:"]
        for t in data["targets"]:
            lines.append(
                "  - " + yaml.safe_dump(t, default_flow_style=True, sort_keys=False).strip()
            )
        if "scale_mm_per_px" in data:
            lines.append(f"scale_mm_per_px: {data['scale_mm_per_px']!r}")
        path.write_text("\n".join(lines) + "\n")
        return path


def _num(src: str, where: str, value: Any, *, positive: bool = True) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{src}: {where} must be a number, got {value!r}")
    if positive and not value > 0:
        raise ConfigError(f"{src}: {where} must be > 0, got {value!r}")
    return float(value)


def parse_targets(data: Any, source: str = "<targets>") -> TargetsConfig:
    """Validate a targets mapping (as loaded from YAML) into a :class:`TargetsConfig`.

    Raises
    ------
    ConfigError
        Naming ``source`` and the bad key or value.
    """
    src = source
    if not isinstance(data, dict):
        raise ConfigError(f"{src}: expected a mapping with 'family' and 'targets'")
    unknown = set(data) - _TOP_KEYS
    if unknown:
        raise ConfigError(f"{src}: unknown key(s) {', '.join(sorted(map(str, unknown)))}")
    family = data.get("family", "tag36h11")
    if family not in FAMILIES:
        raise ConfigError(f"{src}: family {family!r} is not one of {', '.join(FAMILIES)}")
    items = data.get("targets")
    if not isinstance(items, list) or not items:
        raise ConfigError(f"{src}: 'targets' must be a non-empty list")
    scale = data.get("scale_mm_per_px")
    if scale is not None:
        scale = _num(src, "scale_mm_per_px", scale)
    targets: list[Target] = []
    names: set[str] = set()
    ids: dict[int, str] = {}
    for i, item in enumerate(items):
        where = f"targets[{i}]"
        if not isinstance(item, dict):
            raise ConfigError(f"{src}: {where} must be a mapping")
        bad = set(item) - _TARGET_KEYS
        if bad:
            raise ConfigError(
                f"{src}: {where} has unknown key(s) {', '.join(sorted(map(str, bad)))}"
            )
        name = item.get("name")
        if not isinstance(name, str) or not name.strip():
            raise ConfigError(f"{src}: {where} needs a 'name' (a non-empty string)")
        if name in names:
            raise ConfigError(f"{src}: duplicate target name {name!r}")
        names.add(name)
        role = item.get("role", "target")
        if role not in ("target", "reference"):
            raise ConfigError(
                f"{src}: target {name!r}: role must be 'reference' or absent, got {role!r}"
            )
        if "template" in item:
            targets.append(_template_target(src, item, name, role))
        else:
            targets.append(_tag_target(src, item, name, role, family, ids))
    refs = [t.name for t in targets if t.is_reference]
    if len(refs) > 1:
        raise ConfigError(f"{src}: more than one reference target ({', '.join(refs)})")
    if refs and targets[[t.name for t in targets].index(refs[0])].kind != "tag":
        raise ConfigError(f"{src}: the reference target {refs[0]!r} must be a tag")
    if not refs and scale is None:
        raise ConfigError(f"{src}: no reference tag (role: reference) and no scale_mm_per_px")
    if not any(not t.is_reference for t in targets):
        raise ConfigError(f"{src}: no target to measure besides the reference")
    return TargetsConfig(tuple(targets), family, scale, src)


def _template_target(src: str, item: dict, name: str, role: str) -> Target:
    """A template or dot target from its mapping (``template: {center_px, size_px}``)."""
    where = f"target {name!r}"
    if "tag_id" in item:
        raise ConfigError(f"{src}: {where} has both 'tag_id' and 'template'")
    tpl = item["template"]
    if not isinstance(tpl, dict) or "center_px" not in tpl:
        raise ConfigError(f"{src}: {where}: template needs center_px: [x, y]")
    c = tpl["center_px"]
    if not (isinstance(c, (list, tuple)) and len(c) == 2):
        raise ConfigError(f"{src}: {where}: template.center_px must be [x, y]")
    cx = _num(src, f"{where}: template.center_px", c[0], positive=False)
    cy = _num(src, f"{where}: template.center_px", c[1], positive=False)
    size_px = tpl.get("size_px", 48)
    size_px = _num(src, f"{where}: template.size_px", size_px)
    if size_px < 8 or size_px != int(size_px):
        raise ConfigError(f"{src}: {where}: template.size_px must be an integer >= 8")
    kind = item.get("kind", "template")
    if kind not in ("template", "dot"):
        raise ConfigError(f"{src}: {where}: kind must be 'template' or 'dot', got {kind!r}")
    size_mm = item.get("size_mm")
    if size_mm is not None:
        size_mm = _num(src, f"{where}: size_mm", size_mm)
    return Target(name, kind, None, size_mm, role, (cx, cy), int(size_px))


def _tag_target(
    src: str, item: dict, name: str, role: str, family: str, ids: dict[int, str]
) -> Target:
    """A tag target from its mapping; records its ID in ``ids`` (ID -> target name)."""
    where = f"target {name!r}"
    if "tag_id" not in item:
        raise ConfigError(f"{src}: {where} needs 'tag_id' (or a 'template')")
    tag_id = item["tag_id"]
    if isinstance(tag_id, bool) or not isinstance(tag_id, int) or tag_id < 0:
        raise ConfigError(f"{src}: {where}: tag_id must be an integer >= 0, got {tag_id!r}")
    n_ids = tags.family(family).n_ids
    if tag_id >= n_ids:
        raise ConfigError(f"{src}: {where}: {family} has tag IDs 0..{n_ids - 1}, got {tag_id}")
    if tag_id in ids:
        raise ConfigError(
            f"{src}: duplicate tag_id {tag_id} (targets {ids[tag_id]!r} and {name!r})"
        )
    ids[tag_id] = name
    if "size_mm" not in item:
        raise ConfigError(f"{src}: {where} needs 'size_mm' (tag border edge in mm)")
    size_mm = _num(src, f"{where}: size_mm", item["size_mm"])
    kind = item.get("kind", "tag")
    if kind != "tag":
        raise ConfigError(f"{src}: {where}: a tag target cannot have kind {kind!r}")
    return Target(name, "tag", tag_id, size_mm, role)


def load_targets(path: str | Path) -> TargetsConfig:
    """Read and validate a targets YAML file.

    Raises
    ------
    ConfigError
        If the file is missing, is not YAML, or has a bad key or value.
    """
    import yaml

    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"targets file not found: {path}")
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"cannot read targets file {path}: {exc}") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        at = f" at line {mark.line + 1}" if mark is not None else ""
        raise ConfigError(f"{path}: not valid YAML{at}") from None
    return parse_targets(data, str(path))

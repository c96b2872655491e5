"""The targets file: which tag or template is which floor, sizes, and the reference.

Format (YAML)::

    family: tag36h11
    targets:
      - {name: ground, tag_id: 0, size_mm: 120, role: reference}
      - {name: table,  tag_id: 1, size_mm: 120}
      - {name: floor1, tag_id: 2, size_mm: 120}
      - {name: f1_left, template: {center_px: [148, 1904], size_px: 48}, kind: dot}
      - {name: beam_p1, template: {center_px: [300, 20], size_px: 24}, axes: [y]}
      - {name: wall, tag_id: 9, size_mm: 120, role: reference}   # more fixed references
      - {name: bolt, template: {center_px: [40, 60]}, role: reference}
    scale_mm_per_px: 0.5     # only for scenes without a reference tag

Any number of targets may have ``role: reference``: fixed structure (tags, templates or
dots) that does not move with the specimen. The first reference *tag* defines the world
plane and its axes (:mod:`stvision.geometry`); all of them together measure the camera's
own motion frame by frame (:mod:`stvision.camera_motion`).

``size_mm`` is the edge of the tag's border square, the square whose corners the detector
reports (the outer black border of the classic families; see :mod:`stvision.tags`).
``family`` is one of :data:`stvision.tags.FAMILIES`.
Template targets name a patch of ``size_px`` pixels around ``center_px`` (OpenCV
convention, pixel centres at integers) in the first frame; ``kind: dot`` marks a dark
dot to be located by a sub-pixel blob fit instead of correlation. A template whose patch
varies in one direction only (an edge, a band) fixes only the position across it; the tracker
refuses it unless ``axes`` says which image axis alone to track (``[y]`` or ``[x]``): that
coordinate is then tracked and reported, the other left empty.

Validation errors name the file and the bad key or value.
"""

from __future__ import annotations

import unicodedata
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from stvision import tags
from stvision.errors import ConfigError
from stvision.tags import FAMILIES
from stvision.validate import finite, integer, show

__all__ = [
    "AXES",
    "Target",
    "TargetsConfig",
    "load_targets",
    "parse_targets",
    "FAMILIES",
    "tracked_axes",
    "blank_untracked_axes",
    "blank_untracked_state",
    "blank_untracked_live",
]

_TARGET_KEYS = {"name", "tag_id", "size_mm", "role", "template", "kind", "axes"}
#: the image axes a target can be tracked along
AXES = ("x", "y")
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
        A reference is fixed structure: the first reference tag defines the world plane,
        all references measure the camera's motion.
    center_px : tuple of float or None
        First-frame patch centre (template/dot).
    size_px : int or None
        Patch edge in pixels (template/dot).
    axes : tuple of str
        Image axes tracked: ``("x", "y")`` (default), or one of them for a template that
        constrains one direction only (the other coordinate is left empty).
    """

    name: str
    kind: str = "tag"
    tag_id: int | None = None
    size_mm: float | None = None
    role: str = "target"
    center_px: tuple[float, float] | None = None
    size_px: int | None = None
    axes: tuple[str, ...] = AXES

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
        """The reference tag that defines the world plane (the first one), or None."""
        for t in self.targets:
            if t.is_reference and t.kind == "tag":
                return t
        return None

    @property
    def references(self) -> tuple[Target, ...]:
        """Every fixed reference (``role: reference``), the plane's reference tag first."""
        ref = self.reference
        rest = tuple(t for t in self.targets if t.is_reference and t is not ref)
        return ((ref,) if ref is not None else ()) + rest

    @property
    def moving(self) -> tuple[Target, ...]:
        """The targets that are measured (every target but the references)."""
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
                if tuple(t.axes) != AXES:
                    d["axes"] = list(t.axes)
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


#: largest tag or patch edge accepted, mm (a 10 m target is beyond any specimen)
_MAX_SIZE_MM = 10_000.0
#: largest |pixel coordinate| of a template centre (images up to 100 000 px)
_MAX_PX = 100_000.0
_MAX_PATCH_PX = 4096


def _num(src: str, where: str, value: Any, *, positive: bool = True) -> float:
    """A finite number (``positive``: in (0, 10000], a size in mm or mm/px)."""
    if positive:
        return finite(f"{src}: {where}", value, 0, _MAX_SIZE_MM, lo_open=True, err=ConfigError)
    return finite(f"{src}: {where}", value, -_MAX_PX, _MAX_PX, err=ConfigError)


def _check_name(src: str, where: str, name: Any) -> str:
    """A target name: a non-empty string without control characters (a newline or tab
    would break the one-line messages and the CSV rows that carry it)."""
    if not isinstance(name, str) or not name.strip():
        raise ConfigError(f"{src}: {where} needs a 'name' (a non-empty string)")
    bad = [c for c in name if unicodedata.category(c)[0] == "C"]
    if bad:
        raise ConfigError(
            f"{src}: {where}: name {show(name)} contains a control character "
            f"({show(bad[0])}): use letters, digits, spaces and punctuation"
        )
    return name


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
        name = _check_name(src, where, item.get("name"))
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
    refs = [t for t in targets if t.is_reference]
    if not any(t.kind == "tag" for t in refs) and scale is None:
        if refs:
            raise ConfigError(
                f"{src}: the references ({', '.join(t.name for t in refs)}) include no tag: "
                "the world plane needs a reference tag of known size, or give scale_mm_per_px"
            )
        raise ConfigError(f"{src}: no reference tag (role: reference) and no scale_mm_per_px")
    if not any(not t.is_reference for t in targets):
        raise ConfigError(f"{src}: no target to measure besides the references")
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
    size_px = integer(
        f"{src}: {where}: template.size_px",
        tpl.get("size_px", 48),
        8,
        _MAX_PATCH_PX,
        unit="px",
        err=ConfigError,
    )
    kind = item.get("kind", "template")
    if kind not in ("template", "dot"):
        raise ConfigError(f"{src}: {where}: kind must be 'template' or 'dot', got {kind!r}")
    size_mm = item.get("size_mm")
    if size_mm is not None:
        size_mm = _num(src, f"{where}: size_mm", size_mm)
    axes = _axes(src, where, item.get("axes", list(AXES)))
    if role == "reference" and axes != AXES:
        raise ConfigError(f"{src}: {where}: the reference must be tracked along both axes")
    return Target(name, kind, None, size_mm, role, (cx, cy), int(size_px), axes)


def _axes(src: str, where: str, value: Any) -> tuple[str, ...]:
    """``axes: [x]``, ``[y]`` or ``[x, y]`` as a tuple in the order x, y."""
    if not isinstance(value, (list, tuple)) or not value:
        raise ConfigError(f"{src}: {where}: axes must be a list, [x], [y] or [x, y]; got {value!r}")
    bad = [a for a in value if a not in AXES]
    if bad or len(set(value)) != len(value):
        raise ConfigError(f"{src}: {where}: axes must be [x], [y] or [x, y], got {value!r}")
    return tuple(a for a in AXES if a in value)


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
    if "axes" in item:
        raise ConfigError(
            f"{src}: {where}: axes applies to template and dot targets (a tag "
            "constrains both directions)"
        )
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


def tracked_axes(config: TargetsConfig, names: Sequence[str]) -> np.ndarray:
    """``(T, 2)`` bool: which of x, y each named target is tracked along."""
    out = np.ones((len(names), 2), dtype=bool)
    for j, n in enumerate(names):
        axes = config.by_name(n).axes
        out[j] = [a in axes for a in AXES]
    return out


def blank_untracked_axes(config: TargetsConfig, names: Sequence[str], *arrays: np.ndarray) -> None:
    """Set the untracked coordinate of one-axis targets to NaN, in place.

    Each array is ``(N, T, 2, ...)`` (displacement ``(N, T, 2)``, covariance
    ``(N, T, 2, 2)``: rows and columns) or a state dict's ``x_mm``-like ``(N, T)`` entries
    (pass the dict's arrays by name with :func:`blank_untracked_state`).
    """
    mask = tracked_axes(config, names)
    if mask.all():
        return
    for a in arrays:
        for j, k in zip(*np.nonzero(~mask), strict=True):
            a[:, j, k, ...] = np.nan
            if a.ndim == 4:
                a[:, j, :, k] = np.nan


def blank_untracked_state(config: TargetsConfig, names: Sequence[str], state: dict) -> None:
    """Set the state arrays (``x_mm`` ... ``ay_mm_s2`` (N, T), ``std`` (N, T, 6)) of the
    untracked coordinate of one-axis targets to NaN, in place."""
    mask = tracked_axes(config, names)
    if mask.all():
        return
    keys = (("x_mm", "vx_mm_s", "ax_mm_s2"), ("y_mm", "vy_mm_s", "ay_mm_s2"))
    for j, k in zip(*np.nonzero(~mask), strict=True):
        for key in keys[k]:
            if key in state:
                state[key][:, j] = np.nan
        if "std" in state:
            state["std"][:, j, k::2] = np.nan


def blank_untracked_live(config: TargetsConfig, states: dict) -> dict:
    """Live states (name -> :class:`~stvision.records.State`) with the untracked coordinate
    of one-axis targets (position, velocity, acceleration and their std) set to NaN."""
    import dataclasses

    if all(len(t.axes) == 2 for t in config.targets):
        return states
    out = dict(states)
    for t in config.targets:
        if len(t.axes) == 2 or t.name not in out:
            continue
        st = out[t.name]
        k = 0 if t.axes == ("y",) else 1
        names = (("x_mm", "vx_mm_s", "ax_mm_s2"), ("y_mm", "vy_mm_s", "ay_mm_s2"))[k]
        std = np.array(st.std, dtype=np.float64, copy=True)
        std[k::2] = np.nan
        out[t.name] = dataclasses.replace(st, **dict.fromkeys(names, float("nan")), std=std)
    return out

"""Label maps: dataset label ids -> sono_drake schema nodes.

A label map is a small YAML file (shipped ones live in ``label_maps/``)::

    name: cads
    nodes:
      liver: {ids: [5], classes: [liver]}
      kidney: {ids: [2, 3], classes: [kidney_right, kidney_left]}
      ...
    body: {ids: [], classes: [body]}

``ids`` are the integer labels of a multi-label NIfTI file; ``classes`` the file
stems of a folder of per-class binary masks (TotalSegmentator's default output).
Every schema node must appear; a node may list no ids (it is then always absent).
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np
import yaml

from sono_drake.errors import SonoDrakeError

# The default schema: fixed node identities, in label order (label n + 1).
DEFAULT_NODE_NAMES: tuple[str, ...] = (
    "liver",
    "gallbladder",
    "pancreas",
    "kidney",
    "vessel",
    "spine",
    "stomach",
)

SHIPPED_LABEL_MAPS = {
    "totalsegmentator": "totalsegmentator_v2.yaml",
    "totalsegmentator_v2": "totalsegmentator_v2.yaml",
    "cads": "cads.yaml",
}


class LabelMapError(SonoDrakeError, ValueError):
    """A label map (YAML) or its use on a volume is wrong."""


@dataclass(frozen=True)
class LabelMap:
    """Dataset ids / class names grouped into schema nodes."""

    name: str
    # node name -> dataset label ids
    node_ids: dict[str, tuple[int, ...]]
    # node name -> per-class mask file stems
    node_classes: dict[str, tuple[str, ...]]
    # label ids / class stems that mark the body itself (skin mask)
    body_ids: tuple[int, ...] = ()
    body_classes: tuple[str, ...] = ()

    @property
    def node_names(self) -> tuple[str, ...]:
        return tuple(self.node_ids)

    def lookup_table(self, max_id: int) -> np.ndarray:
        """uint8 table t with t[dataset_id] = node label (0 = not a node)."""
        table = np.zeros(max(max_id, self.max_id) + 1, dtype=np.uint8)
        for n, name in enumerate(self.node_names):
            for dataset_id in self.node_ids[name]:
                table[dataset_id] = n + 1
        return table

    @property
    def max_id(self) -> int:
        ids = [i for ids in self.node_ids.values() for i in ids] + list(self.body_ids)
        return max(ids, default=0)

    def all_node_ids(self) -> set[int]:
        return {i for ids in self.node_ids.values() for i in ids}


def _parse(data: dict, source: str) -> LabelMap:
    if not isinstance(data, dict) or "nodes" not in data:
        raise LabelMapError(f"{source}: a label map needs a `nodes:` mapping")
    nodes = data["nodes"]
    if not isinstance(nodes, dict):
        raise LabelMapError(f"{source}: `nodes` must map node names to ids")
    missing = [n for n in DEFAULT_NODE_NAMES if n not in nodes]
    unknown = [n for n in nodes if n not in DEFAULT_NODE_NAMES]
    if unknown:
        raise LabelMapError(
            f"{source}: unknown node(s) {', '.join(unknown)}; "
            f"nodes are {', '.join(DEFAULT_NODE_NAMES)}"
        )
    if missing:
        raise LabelMapError(f"{source}: missing node(s) {', '.join(missing)}")
    node_ids: dict[str, tuple[int, ...]] = {}
    node_classes: dict[str, tuple[str, ...]] = {}
    seen: dict[int, str] = {}
    for name in DEFAULT_NODE_NAMES:
        entry = nodes[name] or {}
        if isinstance(entry, list):  # short form: `liver: [5]`
            entry = {"ids": entry}
        ids = entry.get("ids", []) or []
        if not all(isinstance(i, int) and i > 0 for i in ids):
            raise LabelMapError(f"{source}: node {name}: ids must be positive integers")
        for i in ids:
            if i in seen:
                raise LabelMapError(
                    f"{source}: id {i} is given to both {seen[i]} and {name}"
                )
            seen[i] = name
        node_ids[name] = tuple(ids)
        node_classes[name] = tuple(str(c) for c in entry.get("classes", []) or [])
    body = data.get("body", {}) or {}
    return LabelMap(
        name=str(data.get("name", source)),
        node_ids=node_ids,
        node_classes=node_classes,
        body_ids=tuple(int(i) for i in body.get("ids", []) or []),
        body_classes=tuple(str(c) for c in body.get("classes", []) or []),
    )


def load_label_map(name_or_path: str) -> LabelMap:
    """A shipped label map by name (totalsegmentator, cads) or a YAML file path."""
    if name_or_path in SHIPPED_LABEL_MAPS:
        text = (
            resources.files("sono_drake.anatomy")
            .joinpath("label_maps", SHIPPED_LABEL_MAPS[name_or_path])
            .read_text()
        )
        return _parse(yaml.safe_load(text), name_or_path)
    path = Path(name_or_path)
    if path.suffix.lower() in (".yaml", ".yml"):
        if not path.is_file():
            raise LabelMapError(f"label map file not found: {path}")
        try:
            data = yaml.safe_load(path.read_text())
        except yaml.YAMLError as error:
            raise LabelMapError(f"{path}: not valid YAML ({error})") from None
        return _parse(data, str(path))
    raise LabelMapError(
        f"unknown label map {name_or_path!r}: use totalsegmentator, cads, auto "
        "or a path to a .yaml file"
    )


def detect_label_map(present_ids: np.ndarray) -> LabelMap:
    """Guess the label map of a multi-label volume from the ids it holds.

    Rule (documented for users): ids above 117 (CADS tissue classes such as
    subcutaneous tissue 158) -> cads; TotalSegmentator v2's aorta (52) or IVC (63)
    present -> totalsegmentator; CADS / v1 pancreas (10) or aorta (7) with neither of
    those -> cads; otherwise totalsegmentator.
    """
    ids = {int(i) for i in present_ids if i > 0}
    if any(i > 117 for i in ids):
        return load_label_map("cads")
    if ids & {52, 63}:
        return load_label_map("totalsegmentator")
    if ids & {7, 10} and not ids & {52, 63}:
        return load_label_map("cads")
    return load_label_map("totalsegmentator")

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

Rules a file must follow (each violation is one ``LabelMapError`` line naming the
file, the entry and the problem):
- top-level keys: ``name`` (a string), ``description``, ``nodes``, ``body``;
- ``nodes`` names exactly the schema nodes (``DEFAULT_NODE_NAMES``); each entry is
  empty, a list of ids (short form ``liver: [5]``) or a mapping with ``ids`` and / or
  ``classes`` and no other key;
- ``ids`` is a list of distinct integers in 1..``MAX_LABEL_ID``, no id given to two
  nodes or to a node and the body; ``classes`` is a list of file stems;
- ``body`` is empty or a mapping ``{ids: [..], classes: [..]}``;
- no key appears twice in one mapping.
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


# Top-level keys of a label-map file, and keys of a node / body entry.
_TOP_LEVEL_KEYS = ("name", "description", "nodes", "body")
_ENTRY_KEYS = ("ids", "classes")
# Label ids are looked up through a table indexed by id; this bound keeps it small.
MAX_LABEL_ID = 65535


def _kind(value) -> str:
    """A short description of a YAML value for error messages."""
    if value is None:
        return "nothing"
    if isinstance(value, bool):
        return f"the boolean {value}"
    if isinstance(value, dict):
        return "a mapping"
    if isinstance(value, list):
        return "a list"
    return f"{type(value).__name__} {value!r}"


def _ids(value, where: str, source: str) -> tuple[int, ...]:
    if value is None:
        return ()
    if not isinstance(value, list):
        hint = f" (write `ids: [{value}]`)" if isinstance(value, int) else ""
        raise LabelMapError(
            f"{source}: {where}: ids must be a list of label ids, got "
            f"{_kind(value)}{hint}"
        )
    for i in value:
        if isinstance(i, bool) or not isinstance(i, int) or not 1 <= i <= MAX_LABEL_ID:
            raise LabelMapError(
                f"{source}: {where}: ids must be integers in 1..{MAX_LABEL_ID}, "
                f"got {_kind(i)}"
            )
    twice = sorted({i for i in value if value.count(i) > 1})
    if twice:
        raise LabelMapError(f"{source}: {where}: id {twice[0]} is listed twice")
    return tuple(value)


def _classes(value, where: str, source: str) -> tuple[str, ...]:
    if value is None:
        return ()
    if not isinstance(value, list) or not all(isinstance(c, str) and c for c in value):
        raise LabelMapError(
            f"{source}: {where}: classes must be a list of mask file names "
            f"(e.g. [liver]), got {_kind(value)}"
        )
    return tuple(value)


def _entry(value, where: str, source: str, short_form: bool):
    """(ids, classes) of a node entry (``short_form``) or of the body entry.

    A node entry is nothing (always absent), a list of ids (short form) or a mapping
    with ``ids`` and/or ``classes``; the body entry is nothing or such a mapping.
    """
    if value is None:
        return (), ()
    if isinstance(value, list) and short_form:
        return _ids(value, where, source), ()
    if not isinstance(value, dict):
        if short_form:
            expected = "a list of ids or {ids: [..], classes: [..]}"
            hint = f" (write `{where}: [{value}]`)" if isinstance(value, int) else ""
        else:
            expected = "{ids: [..], classes: [..]}"
            hint = ""
            if isinstance(value, list) and value:
                hint = f" (write `{where}: {{ids: {value}}}`)"
        raise LabelMapError(
            f"{source}: {where} must be {expected}, got {_kind(value)}{hint}"
        )
    unknown = [str(k) for k in value if k not in _ENTRY_KEYS]
    if unknown:
        raise LabelMapError(
            f"{source}: {where}: unknown key(s) {', '.join(unknown)}; "
            f"use {', '.join(_ENTRY_KEYS)}"
        )
    return (
        _ids(value.get("ids"), where, source),
        _classes(value.get("classes"), where, source),
    )


def _parse(data, source: str) -> LabelMap:
    """Validate a label map's YAML content; every problem is one LabelMapError."""
    if not isinstance(data, dict) or "nodes" not in data:
        raise LabelMapError(f"{source}: a label map needs a `nodes:` mapping")
    unknown = [str(k) for k in data if k not in _TOP_LEVEL_KEYS]
    if unknown:
        raise LabelMapError(
            f"{source}: unknown key(s) {', '.join(unknown)}; "
            f"a label map has {', '.join(_TOP_LEVEL_KEYS)}"
        )
    nodes = data["nodes"]
    if not isinstance(nodes, dict):
        raise LabelMapError(
            f"{source}: `nodes` must map node names to ids, got {_kind(nodes)}"
        )
    missing = [n for n in DEFAULT_NODE_NAMES if n not in nodes]
    unknown = [str(n) for n in nodes if n not in DEFAULT_NODE_NAMES]
    if unknown:
        raise LabelMapError(
            f"{source}: unknown node(s) {', '.join(unknown)}; "
            f"nodes are {', '.join(DEFAULT_NODE_NAMES)}"
        )
    if missing:
        raise LabelMapError(
            f"{source}: missing node(s) {', '.join(missing)} (list every node; "
            "`<node>: []` for one the data set does not label)"
        )
    if not isinstance(data.get("name", ""), str):
        raise LabelMapError(f"{source}: name must be a string")
    node_ids: dict[str, tuple[int, ...]] = {}
    node_classes: dict[str, tuple[str, ...]] = {}
    seen: dict[int, str] = {}
    for name in DEFAULT_NODE_NAMES:
        ids, classes = _entry(nodes[name], name, source, short_form=True)
        for i in ids:
            if i in seen:
                raise LabelMapError(
                    f"{source}: id {i} is given to both {seen[i]} and {name}"
                )
            seen[i] = name
        node_ids[name] = ids
        node_classes[name] = classes
    body_ids, body_classes = _entry(data.get("body"), "body", source, short_form=False)
    for i in body_ids:
        if i in seen:
            raise LabelMapError(f"{source}: id {i} is given to both {seen[i]} and body")
    return LabelMap(
        name=str(data.get("name", source)),
        node_ids=node_ids,
        node_classes=node_classes,
        body_ids=body_ids,
        body_classes=body_classes,
    )


class _UniqueKeyLoader(yaml.SafeLoader):
    """SafeLoader that refuses a key given twice in one mapping (YAML would keep
    the last one silently)."""


def _construct_unique_mapping(loader: _UniqueKeyLoader, node, deep: bool = False):
    keys = set()
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=deep)
        try:
            hash(key)
        except TypeError:
            continue  # construct_mapping reports unhashable keys itself
        if key in keys:
            mark = key_node.start_mark
            raise yaml.constructor.ConstructorError(
                None, None, f"key {key!r} given twice", mark
            )
        keys.add(key)
    return loader.construct_mapping(node, deep=deep)


_UniqueKeyLoader.add_constructor(
    yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_unique_mapping
)


def _yaml_problem(error: yaml.YAMLError) -> str:
    """One line: where the YAML error is and what it is."""
    mark = getattr(error, "problem_mark", None)
    problem = getattr(error, "problem", None) or str(error)
    problem = " ".join(str(problem).split())
    if mark is None:
        return problem
    return f"line {mark.line + 1}, column {mark.column + 1}: {problem}"


def parse_label_map_text(text: str, source: str) -> LabelMap:
    """Parse and validate a label map's YAML text (``source`` names it in errors)."""
    try:
        data = yaml.load(text, Loader=_UniqueKeyLoader)  # a SafeLoader
    except yaml.YAMLError as error:
        raise LabelMapError(
            f"{source}: not valid YAML ({_yaml_problem(error)})"
        ) from None
    return _parse(data, source)


def is_label_map_file(label_map: str) -> bool:
    """Whether a label-map value is a YAML file's path (``load_label_map``'s
    rule), not a shipped map's name or "auto"."""
    return Path(str(label_map)).suffix.lower() in (".yaml", ".yml")


def load_label_map(name_or_path: str) -> LabelMap:
    """A shipped label map by name (totalsegmentator, cads) or a YAML file path.

    Raises:
        LabelMapError: unknown name, missing / unreadable file, invalid YAML or a
            content error (module docstring), always with a one-line message.
    """
    if name_or_path in SHIPPED_LABEL_MAPS:
        text = (
            resources.files("sono_drake.anatomy")
            .joinpath("label_maps", SHIPPED_LABEL_MAPS[name_or_path])
            .read_text()
        )
        return parse_label_map_text(text, name_or_path)
    path = Path(name_or_path)
    if is_label_map_file(name_or_path):
        if not path.is_file():
            raise LabelMapError(f"label map file not found: {path}")
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as error:
            raise LabelMapError(
                f"cannot read label map {path}: {error.strerror}"
            ) from None
        except UnicodeDecodeError:
            raise LabelMapError(f"{path}: not a UTF-8 text file") from None
        return parse_label_map_text(text, str(path))
    raise LabelMapError(
        f"unknown label map {name_or_path!r}: use totalsegmentator, cads, auto "
        "or a path to a .yaml file"
    )


def detect_label_map(present_ids: np.ndarray, extent_mm=None) -> LabelMap:
    """Guess the label map of a multi-label volume from the ids it holds.

    Rule (documented for users), in order:
    1. ids above 117 (CADS tissue classes such as subcutaneous tissue 158;
       TotalSegmentator v2 ends at 117) -> cads;
    2. with ``extent_mm`` (id -> (3,) extent in mm along x, y, z) and id 7 present:
       id 7 is CADS's aorta or TotalSegmentator v2's pancreas, told apart by shape:
       taller than 1.5x its width -> cads (a vertical vessel); as wide as tall or
       wider -> totalsegmentator (the pancreas lies across the abdomen).  This
       decides organ-only maps (``--roi_subset``, CADS without its tissue parts);
    3. TotalSegmentator v2's aorta (52) or IVC (63) present -> totalsegmentator;
    4. CADS / v1 pancreas (10) or aorta (7) -> cads; otherwise totalsegmentator.
    Pass the label map's name where a file defeats this guess.
    """
    ids = {int(i) for i in present_ids if i > 0}
    if any(i > 117 for i in ids):
        return load_label_map("cads")
    if extent_mm is not None and 7 in ids:
        x, y, z = (float(v) for v in extent_mm(7))
        if z > 1.5 * max(x, y):
            return load_label_map("cads")
        if max(x, y) >= z:
            return load_label_map("totalsegmentator")
    if ids & {52, 63}:
        return load_label_map("totalsegmentator")
    if ids & {7, 10}:
        return load_label_map("cads")
    return load_label_map("totalsegmentator")

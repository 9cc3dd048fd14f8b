"""Label-map YAML files: valid forms load, every malformed one is one clear line."""

from __future__ import annotations

import numpy as np
import pytest

from sono_drake.anatomy.label_maps import (
    DEFAULT_NODE_NAMES,
    LabelMapError,
    load_label_map,
)
from sono_drake.anatomy.nifti import save_label_map
from sono_drake.cli import main

# Every node but liver, empty: appended to a case's own liver line.
OTHER_NODES = "".join(f"  {name}: []\n" for name in DEFAULT_NODE_NAMES[1:])


@pytest.fixture(scope="module")
def small_map(tmp_path_factory):
    """A 12^3 label map holding id 5 (liver in both shipped maps) in a cube."""
    ids = np.zeros((12, 12, 12), dtype=np.uint8)
    ids[3:8, 3:8, 3:8] = 5
    path = tmp_path_factory.mktemp("label_maps") / "small.nii.gz"
    save_label_map(path, ids, np.eye(4))
    return path


def _yaml(tmp_path, text: str):
    path = tmp_path / "map.yaml"
    path.write_text(text)
    return path


def test_short_and_long_forms_give_the_same_map(tmp_path):
    short = load_label_map(
        str(_yaml(tmp_path, "name: mine\nnodes:\n  liver: [5, 9]\n" + OTHER_NODES))
    )
    long = load_label_map(
        str(
            _yaml(
                tmp_path,
                "name: mine\nnodes:\n  liver: {ids: [5, 9], classes: [liver]}\n"
                + OTHER_NODES
                + "body: {ids: [77]}\n",
            )
        )
    )
    assert short.node_ids["liver"] == long.node_ids["liver"] == (5, 9)
    assert long.node_classes["liver"] == ("liver",)
    assert long.body_ids == (77,)
    assert short.node_ids["stomach"] == ()
    # Table entries by hand: ids 5 and 9 -> liver (node label 1), 77 (body) -> 0.
    table = long.lookup_table(80)
    assert table[5] == table[9] == 1 and table[77] == 0 and table.sum() == 2


def test_a_custom_map_is_used_by_anatomy_info(tmp_path, small_map, capsys):
    # Id 5 mapped to stomach instead of liver: the cube must be reported as stomach.
    text = "nodes:\n" + "".join(
        f"  {name}: {'[5]' if name == 'stomach' else '[]'}\n"
        for name in DEFAULT_NODE_NAMES
    )
    path = _yaml(tmp_path, text)
    assert main(["anatomy-info", str(small_map), "--label-map", str(path)]) == 0
    out = capsys.readouterr().out
    stomach = next(line for line in out.splitlines() if line.startswith("stomach"))
    assert int(stomach.split()[1]) == 5**3


# case -> (YAML text, words the one error line must contain)
MALFORMED = {
    "node_is_a_number": (
        "nodes:\n  liver: 5\n" + OTHER_NODES,
        ["liver must be a list of ids", "liver: [5]"],
    ),
    "ids_is_a_number": (
        "nodes:\n  liver: {ids: 5}\n" + OTHER_NODES,
        ["liver: ids must be a list", "ids: [5]"],
    ),
    "id_is_not_a_positive_integer": (
        "nodes:\n  liver: [5, -2]\n" + OTHER_NODES,
        ["liver: ids must be integers", "-2"],
    ),
    "id_listed_twice": (
        "nodes:\n  liver: [5, 9, 5]\n" + OTHER_NODES,
        ["liver: id 5 is listed twice"],
    ),
    "complex_key": (
        "nodes:\n  liver: [5]\n" + OTHER_NODES + "? [a, b]\n: 1\n",
        ["not valid YAML", "unhashable"],
    ),
    "id_is_a_string": (
        "nodes:\n  liver: [five]\n" + OTHER_NODES,
        ["liver: ids must be integers", "'five'"],
    ),
    "classes_is_a_number": (
        "nodes:\n  liver: {classes: 3}\n" + OTHER_NODES,
        ["liver: classes must be a list"],
    ),
    "unknown_entry_key": (
        "nodes:\n  liver: {id: [5]}\n" + OTHER_NODES,
        ["liver: unknown key(s) id", "use ids, classes"],
    ),
    "body_is_a_list": (
        "nodes:\n  liver: [5]\n" + OTHER_NODES + "body: [1, 2]\n",
        ["body must be {ids: [..], classes: [..]}", "body: {ids: [1, 2]}"],
    ),
    "body_is_a_number": (
        "nodes:\n  liver: [5]\n" + OTHER_NODES + "body: 3\n",
        ["body must be {ids: [..], classes: [..]}"],
    ),
    "body_ids_is_a_number": (
        "nodes:\n  liver: [5]\n" + OTHER_NODES + "body: {ids: 3}\n",
        ["body: ids must be a list"],
    ),
    "body_shares_a_node_id": (
        "nodes:\n  liver: [5]\n" + OTHER_NODES + "body: {ids: [5]}\n",
        ["id 5 is given to both liver and body"],
    ),
    "id_on_two_nodes": (
        "nodes:\n  liver: [5]\n" + OTHER_NODES.replace("stomach: []", "stomach: [5]"),
        ["id 5 is given to both liver and stomach"],
    ),
    "syntax_error": (
        "nodes:\n  liver: [5\n" + OTHER_NODES,
        ["not valid YAML", "line 3"],
    ),
    "duplicate_key": (
        "nodes:\n  liver: [5]\n  liver: [6]\n" + OTHER_NODES,
        ["not valid YAML", "'liver' given twice"],
    ),
    "unknown_node": (
        "nodes:\n  liver: [5]\n  livers: [6]\n" + OTHER_NODES,
        ["unknown node(s) livers", "nodes are liver, gallbladder"],
    ),
    "missing_node": (
        "nodes:\n  liver: [5]\n",
        ["missing node(s) gallbladder, pancreas"],
    ),
    "nodes_is_a_list": ("nodes: [liver, stomach]\n", ["`nodes` must map node names"]),
    "no_nodes_key": ("name: mine\n", ["needs a `nodes:` mapping"]),
    "empty_file": ("", ["needs a `nodes:` mapping"]),
    "unknown_top_level_key": (
        "nodes:\n  liver: [5]\n" + OTHER_NODES + "bodies: {ids: [1]}\n",
        ["unknown key(s) bodies"],
    ),
    "name_is_a_list": (
        "name: [a, b]\nnodes:\n  liver: [5]\n" + OTHER_NODES,
        ["name must be a string"],
    ),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_malformed_label_map_is_one_line_and_exit_2(tmp_path, small_map, capsys, case):
    text, expected = MALFORMED[case]
    path = _yaml(tmp_path, text)
    code = main(["anatomy-info", str(small_map), "--label-map", str(path)])
    captured = capsys.readouterr()
    assert code == 2
    lines = captured.err.splitlines()
    assert len(lines) == 1, captured.err
    assert lines[0].startswith("sono-drake anatomy-info: error: ")
    assert str(path) in lines[0]
    for words in expected:
        assert words in lines[0], lines[0]
    assert captured.out == ""


def test_missing_label_map_file_is_one_line(tmp_path, small_map, capsys):
    missing = tmp_path / "absent.yaml"
    code = main(["anatomy-info", str(small_map), "--label-map", str(missing)])
    lines = capsys.readouterr().err.splitlines()
    assert code == 2 and len(lines) == 1
    assert f"label map file not found: {missing}" in lines[0]


def test_label_map_that_is_not_text_is_one_line(tmp_path, small_map, capsys):
    path = tmp_path / "binary.yaml"
    path.write_bytes(b"\xff\xfe\x00nodes")
    code = main(["anatomy-info", str(small_map), "--label-map", str(path)])
    lines = capsys.readouterr().err.splitlines()
    assert code == 2 and len(lines) == 1
    assert "not a UTF-8 text file" in lines[0]


def test_malformed_map_raises_the_typed_error(tmp_path):
    path = _yaml(tmp_path, "nodes:\n  liver: 5\n" + OTHER_NODES)
    with pytest.raises(LabelMapError):
        load_label_map(str(path))


@pytest.mark.parametrize("name", ["totalsegmentator", "cads"])
def test_shipped_maps_pass_the_checks(name):
    mapping = load_label_map(name)
    assert mapping.node_names == DEFAULT_NODE_NAMES
    # Liver is id 5 in both TotalSegmentator v2 and CADS.
    assert mapping.node_ids["liver"] == (5,)

"""McapLog: every message decodes with the official Foxglove classes and carries
what was written; times, schemas and JSON follow the documented rules."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from foxglove_schemas_protobuf.SceneEntityDeletion_pb2 import SceneEntityDeletion
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from mcap.reader import make_reader

from sono_drake.errors import OutputPathError
from sono_drake.logs.mcap_io import McapLog, quaternion_xyzw
from sono_drake.logs.schemas import JSON_TOPICS, PROTOBUF_TOPICS

from .conftest import METADATA, SECTOR, TIMES, WRENCH, X_WB, X_WP

OFFICIAL = {
    "foxglove.FrameTransforms": FrameTransforms,
    "foxglove.PoseInFrame": PoseInFrame,
    "foxglove.JointStates": JointStates,
    "foxglove.RawImage": RawImage,
    "foxglove.SceneUpdate": SceneUpdate,
    "foxglove.Log": Log,
}


def _messages(path) -> list[tuple[str, str, str, int, int, bytes]]:
    """(topic, schema name, encoding, log_time, publish_time, data) in file order."""
    with open(path, "rb") as stream:
        reader = make_reader(stream)
        return [
            (
                channel.topic,
                schema.name,
                channel.message_encoding,
                message.log_time,
                message.publish_time,
                message.data,
            )
            for schema, channel, message in reader.iter_messages(log_time_order=False)
        ]


def _decoded(path, topic: str) -> list:
    return [
        OFFICIAL[schema].FromString(data)
        for name, schema, _, _, _, data in _messages(path)
        if name == topic
    ]


def _stamp_s(stamp) -> float:
    return stamp.seconds + stamp.nanos / 1e9


def test_every_protobuf_message_decodes_with_the_official_classes(every_method_log):
    expected = dict(PROTOBUF_TOPICS)
    seen = set()
    for topic, schema, encoding, _, _, data in _messages(every_method_log):
        if encoding == "protobuf":
            assert schema == expected[topic]
            OFFICIAL[schema].FromString(data)  # raises on a bad message
            seen.add(topic)
    assert seen == set(expected)


def test_pose_carries_translation_and_quaternion(every_method_log):
    (first, *_) = _decoded(every_method_log, "/probe/pose")
    assert first.frame_id == "world"
    position, q = first.pose.position, first.pose.orientation
    assert (position.x, position.y, position.z) == (0.5, -0.25, 0.125)
    half = math.sqrt(0.5)  # 90 deg about z: (0, 0, sin 45, cos 45)
    assert (q.x, q.y, q.z, q.w) == pytest.approx((0.0, 0.0, half, half), abs=1e-15)


def test_frame_transforms_carry_parent_child_and_pose(every_method_log):
    messages = _decoded(every_method_log, "/tf")
    assert len(messages) == len(TIMES)
    world_b, world_p = messages[1].transforms
    assert (world_b.parent_frame_id, world_b.child_frame_id) == ("world", "B")
    assert (world_p.parent_frame_id, world_p.child_frame_id) == ("world", "P")
    t = world_b.translation
    assert (t.x, t.y, t.z) == tuple(X_WB[:3, 3])
    r = world_b.rotation
    assert (r.x, r.y, r.z, r.w) == (0.0, 0.0, 0.0, 1.0)
    assert world_p.translation.y == X_WP[1, 3]
    assert _stamp_s(world_p.timestamp) == pytest.approx(TIMES[1], abs=1e-12)


def _quaternion_product(a, b):
    """Hamilton product of (x, y, z, w) quaternions."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    )


def _axis_rotation(axis: str, angle: float):
    """Rotation matrix and quaternion (x, y, z, w) of ``angle`` about one axis."""
    c, s = math.cos(angle), math.sin(angle)
    R = {
        "x": [[1, 0, 0], [0, c, -s], [0, s, c]],
        "y": [[c, 0, s], [0, 1, 0], [-s, 0, c]],
        "z": [[c, -s, 0], [s, c, 0], [0, 0, 1]],
    }[axis]
    q = [0.0, 0.0, 0.0, math.cos(angle / 2)]
    q["xyz".index(axis)] = math.sin(angle / 2)
    return np.array(R, float), tuple(q)


@pytest.mark.parametrize(
    "angles",
    [
        (0.3, -1.2, 2.0),  # trace > 0
        (0.0, 0.0, math.pi),  # half turns: x, y, z the largest component
        (0.0, math.pi, 0.0),
        (math.pi, 0.0, 0.0),
        (3.1, 3.0, -3.1),
    ],
)
def test_quaternion_matches_the_product_of_axis_rotations(angles):
    Rz, qz = _axis_rotation("z", angles[0])
    Ry, qy = _axis_rotation("y", angles[1])
    Rx, qx = _axis_rotation("x", angles[2])
    expected = _quaternion_product(_quaternion_product(qz, qy), qx)
    if expected[3] < 0:  # q and -q are one rotation; the log writes w >= 0
        expected = tuple(-c for c in expected)
    assert quaternion_xyzw(Rz @ Ry @ Rx) == pytest.approx(expected, abs=1e-12)


def test_joint_states_round_trip(every_method_log):
    last = _decoded(every_method_log, "/arm/joint_states")[-1]
    names = [joint.name for joint in last.joints]
    assert names == ["a1", "a2"]
    a2 = last.joints[1]
    assert (a2.position, a2.velocity, a2.effort) == (2.0, 0.5, -2.0)


def test_raw_image_round_trips_pixels(every_method_log):
    image = _decoded(every_method_log, "/us/sector")[0]
    assert (image.width, image.height, image.step) == (5, 4, 15)
    assert image.encoding == "rgb8" and image.frame_id == "image"
    pixels = np.frombuffer(image.data, np.uint8).reshape(4, 5, 3)
    np.testing.assert_array_equal(pixels, SECTOR)


def test_scene_updates_carry_mesh_and_lines(every_method_log):
    (phantom,) = _decoded(every_method_log, "/scene/phantom")
    (entity,) = phantom.entities
    assert (entity.id, entity.frame_id, entity.frame_locked) == ("phantom", "B", True)
    (triangles,) = entity.triangles
    assert len(triangles.points) == 4
    assert (triangles.points[3].x, triangles.points[3].z) == (0.0, 1.0)
    assert list(triangles.indices) == [0, 1, 2, 0, 1, 3]
    color = triangles.color
    assert (color.r, color.g, color.b, color.a) == (1.0, 0.5, 0.25, 0.8)

    (plan,) = _decoded(every_method_log, "/scene/plan")
    (deletion,) = plan.deletions
    assert deletion.type == SceneEntityDeletion.ALL
    (lines,) = plan.entities
    assert len(lines.lines) == 2
    assert all(line.type == LinePrimitive.LINE_STRIP for line in lines.lines)
    assert [len(line.points) for line in lines.lines] == [3, 2]
    assert lines.lines[0].thickness == 0.002 and not lines.lines[0].scale_invariant
    assert lines.lines[1].color.r == 1.0 and lines.lines[1].color.g == 0.0
    assert _stamp_s(lines.timestamp) == pytest.approx(0.1, abs=1e-12)


def test_log_line_has_level_name_and_text(every_method_log):
    (line,) = _decoded(every_method_log, "/log")
    assert line.level == Log.WARNING
    assert (line.name, line.message) == ("planner", "no goal reached")


def test_unknown_log_level_raises(tmp_path):
    with McapLog(tmp_path / "x.mcap") as log, pytest.raises(ValueError, match="level"):
        log.log(0.0, "verbose", "x", "y")


def test_json_messages_parse_and_carry_the_payload(every_method_log):
    found = [
        (schema, json.loads(data))
        for topic, schema, encoding, _, _, data in _messages(every_method_log)
        if topic == "/probe/wrench"
    ]
    assert len(found) == len(TIMES)
    schema, payload = found[0]
    assert schema == JSON_TOPICS["/probe/wrench"]["title"]
    assert payload == WRENCH


def test_json_schema_is_published_in_the_file(every_method_log):
    with open(every_method_log, "rb") as stream:
        summary = make_reader(stream).get_summary()
    by_name = {schema.name: schema for schema in summary.schemas.values()}
    record = by_name["sono_drake.PlannerTiming"]
    assert record.encoding == "jsonschema"
    assert json.loads(record.data) == JSON_TOPICS["/planner/timing"]
    json_channels = [c for c in summary.channels.values() if c.topic in JSON_TOPICS]
    assert {c.message_encoding for c in json_channels} == {"json"}


def test_nan_and_infinity_become_null(tmp_path):
    path = tmp_path / "nan.mcap"
    payload = dict(WRENCH, force_n=[float("nan"), 1.0, float("inf")])
    payload["tracking_error_mm"] = np.float32("nan")
    payload["torque_nm"] = np.array([0.0, -np.inf, 2.0])
    with McapLog(path) as log:
        log.json("/probe/wrench", 0.0, payload)
    ((_, _, _, _, _, data),) = _messages(path)
    assert b"NaN" not in data and b"Infinity" not in data
    decoded = json.loads(data)
    assert decoded["force_n"] == [None, 1.0, None]
    assert decoded["tracking_error_mm"] is None
    assert decoded["torque_nm"] == [0.0, None, 2.0]


def test_optional_fields_without_a_value_are_left_out(tmp_path):
    """The schemas have no null type (Foxglove cannot read one): an optional field
    with None or a non-finite value is absent; a required one keeps null."""
    path = tmp_path / "optional.mcap"
    status = {"mode": "planning", "actions": 0, "tau": 0.1, "target": "liver"}
    with McapLog(path) as log:
        log.json("/probe/wrench", 0.0, dict(WRENCH, patch_offset_mm=None))
        log.json("/probe/wrench", 0.1, dict(WRENCH, patch_offset_mm=np.float64("nan")))
        log.json("/probe/wrench", 0.2, dict(WRENCH, normal_force_n=float("nan")))
        log.json("/planner/status", 0.0, dict(status, d_goal=None))
        log.json("/planner/status", 0.1, dict(status, d_goal=0.25))
    decoded = [json.loads(data) for *_, data in _messages(path)]
    assert "patch_offset_mm" not in decoded[0] and "patch_offset_mm" not in decoded[1]
    assert decoded[2]["patch_offset_mm"] == 3.5 and decoded[2]["normal_force_n"] is None
    assert decoded[3] == status and decoded[4] == dict(status, d_goal=0.25)


def test_numpy_values_are_written_as_plain_numbers(tmp_path):
    path = tmp_path / "numpy.mcap"
    payload = dict(WRENCH, normal_force_n=np.float32(2.5), torque_nm=np.zeros(3))
    payload["coupled"] = np.bool_(False)
    with McapLog(path) as log:
        log.json("/probe/wrench", 0.0, payload)
    ((_, _, _, _, _, data),) = _messages(path)
    decoded = json.loads(data)
    assert decoded["normal_force_n"] == 2.5
    assert decoded["torque_nm"] == [0.0, 0.0, 0.0]
    assert decoded["coupled"] is False


def test_unknown_json_topic_raises(tmp_path):
    with McapLog(tmp_path / "x.mcap") as log:
        with pytest.raises(ValueError, match="/probe/unknown"):
            log.json("/probe/unknown", 0.0, {})


def test_log_time_and_publish_time_are_simulation_nanoseconds(every_method_log):
    per_topic: dict[str, list[int]] = {}
    for topic, _, _, log_time, publish_time, _ in _messages(every_method_log):
        assert log_time == publish_time
        per_topic.setdefault(topic, []).append(log_time)
    assert per_topic["/probe/pose"] == [0, 50_000_000, 100_000_000]
    for times in per_topic.values():
        assert times == sorted(times)


def test_decreasing_time_raises_naming_the_topic(tmp_path):
    with McapLog(tmp_path / "x.mcap") as log:
        log.pose("/probe/pose", 1.0, "world", np.eye(4))
        log.pose("/probe/pose", 1.0, "world", np.eye(4))  # equal is fine
        log.pose("/probe/pose_desired", 0.5, "world", np.eye(4))  # other topic
        with pytest.raises(ValueError, match="/probe/pose"):
            log.pose("/probe/pose", 0.999, "world", np.eye(4))


@pytest.mark.parametrize("t", [-0.1, float("nan"), float("inf")])
def test_negative_or_non_finite_time_raises(tmp_path, t):
    with McapLog(tmp_path / "x.mcap") as log, pytest.raises(ValueError, match="/tf"):
        log.frame_transforms(t, [])


def test_a_topic_keeps_its_schema(tmp_path):
    with McapLog(tmp_path / "x.mcap") as log:
        with pytest.raises(ValueError, match="foxglove.RawImage"):
            log.pose("/us/sector", 0.0, "world", np.eye(4))
        with pytest.raises(ValueError, match="JSON topic"):
            log.pose("/probe/wrench", 0.0, "world", np.eye(4))
        log.pose("/tool/pose", 0.0, "world", np.eye(4))  # a new topic is fine
        with pytest.raises(ValueError, match="foxglove.PoseInFrame"):
            log.raw_image("/tool/pose", 0.1, "image", SECTOR)
        # A protobuf topic is no JSON one either (the documented ValueError).
        with pytest.raises(ValueError, match="carries foxglove.PoseInFrame"):
            log.json("/tool/pose", 0.2, {"x": 1.0})


def test_a_log_that_cannot_start_leaves_no_file(tmp_path, monkeypatch):
    from mcap.writer import Writer

    def refuse(self, name, data):
        raise OSError("disk full")

    monkeypatch.setattr(Writer, "add_metadata", refuse)
    path = tmp_path / "x.mcap"
    with pytest.raises(OSError, match="disk full"):
        McapLog(path, metadata={"scenario": {"name": "default"}})
    assert not path.exists()


def test_bad_shapes_raise(tmp_path):
    with McapLog(tmp_path / "x.mcap") as log:
        with pytest.raises(ValueError, match="4 x 4"):
            log.pose("/probe/pose", 0.0, "world", np.eye(3))
        with pytest.raises(ValueError, match="uint8"):
            log.raw_image("/us/sector", 0.0, "image", SECTOR.astype(float))
        with pytest.raises(ValueError, match="2 joint names but 1 positions"):
            log.joint_states(0.0, ["a", "b"], [0.0])


def test_metadata_round_trips(every_method_log):
    with open(every_method_log, "rb") as stream:
        records = {m.name: m.metadata for m in make_reader(stream).iter_metadata()}
    for name, data in METADATA.items():
        assert records[name] == data
    assert records["log_end"]["status"] == "complete"


def test_add_metadata_refuses_non_strings(tmp_path):
    with McapLog(tmp_path / "x.mcap") as log, pytest.raises(ValueError, match="seed"):
        log.add_metadata("run", {"seed": 3})


def test_bad_metadata_is_refused_before_the_file_is_created(tmp_path):
    with pytest.raises(ValueError, match="seed"):
        McapLog(tmp_path / "x.mcap", {"run": {"seed": 3}})
    assert not (tmp_path / "x.mcap").exists()


def test_close_is_idempotent_and_later_writes_raise(tmp_path):
    log = McapLog(tmp_path / "x.mcap")
    log.log(0.0, "info", "x", "y")
    log.close()
    log.close()
    assert log.closed
    with pytest.raises(ValueError, match="closed"):
        log.log(1.0, "info", "x", "y")
    with open(tmp_path / "x.mcap", "rb") as stream:
        assert len(list(make_reader(stream).iter_messages())) == 1


def test_missing_parent_folder_is_a_clear_error(tmp_path):
    with pytest.raises(OutputPathError, match="does not exist"):
        McapLog(tmp_path / "no_such_folder" / "log.mcap")

"""McapLog: write one run as an MCAP file that Foxglove and Rerun open as is.

Well-known data goes out as protobuf-encoded Foxglove schemas (frame transforms,
poses, joint states, the sector image, 3D scene entities, log lines); sono_drake's own
data as JSON on the channels of ``sono_drake.logs.schemas.JSON_TOPICS``, each with its
JSON Schema in the file.  docs/logs.md lists the topics and frames.

Time base: every ``t`` is SIMULATION time in seconds; a message's log time and
publish time are both ``round(t * 1e9)`` nanoseconds (so viewers show dates in
1970).  Per topic, times must not decrease (ValueError naming the topic); different
topics interleave freely.

Argument order: a method for a fixed topic takes ``t`` first (``frame_transforms``,
``joint_states``, ``log``); a method for a caller-chosen topic takes ``topic``, then
``t`` (``pose``, ``raw_image``, ``scene_update``, ``json``).  A topic keeps the schema
of its first message; writing another schema to it raises ValueError.

Abort guarantee: used as a context manager, the file is finished (chunk, indexes,
summary, footer) however the block ends, an exception or a KeyboardInterrupt
included, so every message written before it can be read back.  A metadata record
``log_end`` says how the log ended: ``status`` "complete" or "aborted" (then
``exception`` names the exception's type) and ``message_count``.  A process killed
outright (SIGKILL, power loss) leaves a file without footer; the reader
(``sono_drake.logs.mcap_read``) still recovers the chunks written until then.
"""

from __future__ import annotations

import json as json_module
import math
from collections.abc import Iterable, Sequence
from pathlib import Path
from types import TracebackType

import numpy as np
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.Point3_pb2 import Point3
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneEntityDeletion_pb2 import SceneEntityDeletion
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import build_file_descriptor_set

from sono_drake import __version__
from sono_drake.errors import OutputPathError
from sono_drake.logs.schemas import JSON_TOPICS, LOG_LEVELS, PROTOBUF_TOPICS

# Name of the metadata record close() writes.
LOG_END_RECORD = "log_end"

_PROTOBUF_SCHEMA_OF_TOPIC = dict(PROTOBUF_TOPICS)
# The optional fields of each JSON topic: left out of a message when they have no
# value (None or a non-finite number), as the schemas say.
_OPTIONAL_FIELDS = {
    topic: tuple(
        name for name in schema["properties"] if name not in schema["required"]
    )
    for topic, schema in JSON_TOPICS.items()
}
# foxglove.Log levels: DEBUG = 1 ... FATAL = 5 in LOG_LEVELS order.
_LOG_LEVEL_VALUES = {name: value for value, name in enumerate(LOG_LEVELS, start=1)}


class _Channel:
    """A registered channel and the time of its last message."""

    __slots__ = ("id", "schema_name", "last_ns", "count")

    def __init__(self, channel_id: int, schema_name: str) -> None:
        self.id = channel_id
        self.schema_name = schema_name
        self.last_ns = -1
        self.count = 0


class McapLog:
    """One MCAP log file, written message by message (see the module docstring).

    Args:
        path: the ``.mcap`` file to write (replaced if it exists); its folder must
            exist.
        metadata: records to write first, name -> {key: value} (strings only).

    Raises:
        OutputPathError: the folder does not exist, or the file cannot be opened.
        ValueError: a metadata value is not a string (nothing is created).
    """

    def __init__(
        self, path: str | Path, metadata: dict[str, dict[str, str]] | None = None
    ) -> None:
        self.path = Path(path)
        metadata = metadata or {}
        for name, data in metadata.items():  # before the file exists
            _check_metadata(name, data)
        if not self.path.parent.is_dir():
            raise OutputPathError(
                f"log {self.path}: folder {self.path.parent} does not exist"
            )
        if self.path.is_dir():
            raise OutputPathError(f"log {self.path} is an existing folder")
        try:
            self._file = open(self.path, "wb")
        except OSError as error:
            raise OutputPathError(
                f"cannot write log {self.path}: {error.strerror}"
            ) from None
        self._closed = False
        try:
            self._writer = Writer(self._file, compression=CompressionType.ZSTD)
            self._writer.start(profile="", library=f"sono_drake {__version__}")
            self._channels: dict[str, _Channel] = {}
            self._schema_ids: dict[str, int] = {}
            self._message_count = 0
            for name, data in metadata.items():
                self._writer.add_metadata(name, dict(data))
        except BaseException:  # no open handle, no header-only file left behind
            self._file.close()
            self.path.unlink(missing_ok=True)
            self._closed = True
            raise

    # ---- life cycle ---------------------------------------------------------------
    def __enter__(self) -> McapLog:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        self._finish(exc_type)

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """Finish the file (idempotent): a ``log_end`` record, indexes, footer."""
        self._finish(None)

    def _finish(self, exc_type: type[BaseException] | None) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            end = {"status": "complete" if exc_type is None else "aborted"}
            if exc_type is not None:
                end["exception"] = exc_type.__name__
            end["message_count"] = str(self._message_count)
            self._writer.add_metadata(LOG_END_RECORD, end)
            self._writer.finish()
        finally:
            self._file.close()

    def _check_open(self) -> None:
        if self._closed:
            raise ValueError(f"McapLog {self.path} is closed")

    # ---- records ------------------------------------------------------------------
    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """Write a metadata record ``name`` with string keys and values."""
        self._check_open()
        _check_metadata(name, data)
        self._writer.add_metadata(name, dict(data))

    def _time_ns(self, topic: str, t: float) -> int:
        if not math.isfinite(t) or t < 0:
            raise ValueError(f"{topic}: time must be finite and >= 0 s, got {t}")
        time_ns = round(t * 1e9)
        channel = self._channels.get(topic)
        if channel is not None and time_ns < channel.last_ns:
            raise ValueError(
                f"{topic}: time {t} s is before the previous message's "
                f"{channel.last_ns / 1e9} s"
            )
        return time_ns

    def _protobuf_channel(self, topic: str, message_class) -> _Channel:
        schema_name = message_class.DESCRIPTOR.full_name
        channel = self._channels.get(topic)
        if channel is None:
            if topic in JSON_TOPICS:
                raise ValueError(f"{topic} is a JSON topic, not {schema_name}")
            expected = _PROTOBUF_SCHEMA_OF_TOPIC.get(topic, schema_name)
            if expected != schema_name:
                raise ValueError(f"{topic} carries {expected}, not {schema_name}")
            schema_id = self._schema_ids.get(schema_name)
            if schema_id is None:
                schema_id = self._writer.register_schema(
                    name=schema_name,
                    encoding=SchemaEncoding.Protobuf,
                    data=build_file_descriptor_set(message_class).SerializeToString(),
                )
                self._schema_ids[schema_name] = schema_id
            channel = self._register(
                topic, schema_name, schema_id, MessageEncoding.Protobuf
            )
        elif channel.schema_name != schema_name:
            raise ValueError(
                f"{topic} carries {channel.schema_name}, not {schema_name}"
            )
        return channel

    def _json_channel(self, topic: str) -> _Channel:
        channel = self._channels.get(topic)
        if channel is not None and channel.schema_name != JSON_TOPICS.get(
            topic, {}
        ).get("title"):
            raise ValueError(f"{topic} carries {channel.schema_name}, not JSON")
        if channel is None:
            schema = JSON_TOPICS.get(topic)
            if schema is None:
                raise ValueError(
                    f"unknown JSON topic {topic!r}; JSON topics are "
                    f"{', '.join(JSON_TOPICS)}"
                )
            schema_id = self._writer.register_schema(
                name=schema["title"],
                encoding=SchemaEncoding.JSONSchema,
                data=json_module.dumps(schema).encode("utf-8"),
            )
            channel = self._register(
                topic, schema["title"], schema_id, MessageEncoding.JSON
            )
        return channel

    def _register(
        self, topic: str, schema_name: str, schema_id: int, message_encoding: str
    ) -> _Channel:
        channel_id = self._writer.register_channel(
            topic=topic, message_encoding=message_encoding, schema_id=schema_id
        )
        channel = self._channels[topic] = _Channel(channel_id, schema_name)
        return channel

    def _write(self, channel: _Channel, time_ns: int, data: bytes) -> None:
        self._writer.add_message(
            channel_id=channel.id,
            log_time=time_ns,
            data=data,
            publish_time=time_ns,
            sequence=channel.count,
        )
        channel.last_ns = time_ns
        channel.count += 1
        self._message_count += 1

    def _write_protobuf(self, topic: str, time_ns: int, message) -> None:
        channel = self._protobuf_channel(topic, type(message))
        self._write(channel, time_ns, message.SerializeToString())

    # ---- Foxglove messages --------------------------------------------------------
    def frame_transforms(
        self, t: float, transforms: Iterable[tuple[str, str, np.ndarray]]
    ) -> None:
        """Frame transforms on ``/tf`` (foxglove.FrameTransforms).

        Args:
            t: simulation time, s.
            transforms: (parent_frame_id, child_frame_id, X_parent_child): X is the
                4 x 4 pose of the child frame in the parent frame (metres).
        """
        self._check_open()
        topic = "/tf"
        time_ns = self._time_ns(topic, t)
        message = FrameTransforms()
        for parent, child, X in transforms:
            transform = message.transforms.add()
            _set_stamp(transform.timestamp, time_ns)
            transform.parent_frame_id = parent
            transform.child_frame_id = child
            _set_translation_rotation(transform.translation, transform.rotation, X)
        self._write_protobuf(topic, time_ns, message)

    def pose(self, topic: str, t: float, frame_id: str, X: np.ndarray) -> None:
        """A pose in a frame (foxglove.PoseInFrame), e.g. ``/probe/pose``.

        Args:
            topic: the channel (``/probe/pose``, ``/probe/pose_desired``, ...).
            t: simulation time, s.
            frame_id: the frame the pose is expressed in (e.g. "world").
            X: 4 x 4 pose of the object in ``frame_id`` (metres).
        """
        self._check_open()
        time_ns = self._time_ns(topic, t)
        message = PoseInFrame(frame_id=frame_id)
        _set_stamp(message.timestamp, time_ns)
        _set_translation_rotation(message.pose.position, message.pose.orientation, X)
        self._write_protobuf(topic, time_ns, message)

    def joint_states(
        self,
        t: float,
        names: Sequence[str],
        positions: Sequence[float],
        velocities: Sequence[float] | None = None,
        efforts: Sequence[float] | None = None,
    ) -> None:
        """Arm joint states on ``/arm/joint_states`` (foxglove.JointStates).

        Args:
            t: simulation time, s.
            names: joint names.
            positions: rad (revolute) or m (prismatic), one per name.
            velocities: rad/s or m/s, one per name (None: not logged).
            efforts: N m or N, one per name (None: not logged).
        """
        self._check_open()
        topic = "/arm/joint_states"
        time_ns = self._time_ns(topic, t)
        columns = {"positions": positions, "velocities": velocities, "efforts": efforts}
        columns = {
            key: np.asarray(value, float).tolist()
            for key, value in columns.items()
            if value is not None
        }
        for key, values in columns.items():
            if len(values) != len(names):
                raise ValueError(
                    f"{topic}: {len(names)} joint names but {len(values)} {key}"
                )
        message = JointStates()
        _set_stamp(message.timestamp, time_ns)
        for j, name in enumerate(names):
            joint = message.joints.add(name=name, position=columns["positions"][j])
            if "velocities" in columns:
                joint.velocity = columns["velocities"][j]
            if "efforts" in columns:
                joint.effort = columns["efforts"][j]
        self._write_protobuf(topic, time_ns, message)

    def raw_image(self, topic: str, t: float, frame_id: str, rgb: np.ndarray) -> None:
        """An RGB picture (foxglove.RawImage, encoding "rgb8"), e.g. ``/us/sector``.

        Args:
            topic: the channel.
            t: simulation time, s.
            frame_id: the image's frame ("image").
            rgb: (H, W, 3) uint8, row 0 at the top.
        """
        self._check_open()
        if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
            raise ValueError(
                f"{topic}: rgb must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}"
            )
        time_ns = self._time_ns(topic, t)
        height, width, _ = rgb.shape
        message = RawImage(
            frame_id=frame_id,
            width=width,
            height=height,
            encoding="rgb8",
            step=3 * width,
            data=np.ascontiguousarray(rgb).tobytes(),
        )
        _set_stamp(message.timestamp, time_ns)
        self._write_protobuf(topic, time_ns, message)

    def scene_update(
        self,
        topic: str,
        t: float,
        entities: Iterable[SceneEntity],
        deletions_all: bool = False,
    ) -> None:
        """3D entities (foxglove.SceneUpdate), e.g. ``/scene/phantom``.

        Args:
            topic: the channel.
            t: simulation time, s; stamps the entities and the deletion.
            entities: from :func:`mesh_entity` / :func:`lines_entity`; an entity
                replaces the one with the same id on this topic.
            deletions_all: first delete every entity shown on this topic (a new
                plan replaces the old one's branches).
        """
        self._check_open()
        time_ns = self._time_ns(topic, t)
        message = SceneUpdate()
        if deletions_all:
            deletion = message.deletions.add(type=SceneEntityDeletion.ALL)
            _set_stamp(deletion.timestamp, time_ns)
        for entity in entities:
            stamped = message.entities.add()
            stamped.CopyFrom(entity)
            _set_stamp(stamped.timestamp, time_ns)
        self._write_protobuf(topic, time_ns, message)

    def log(self, t: float, level: str, name: str, message: str) -> None:
        """A log line on ``/log`` (foxglove.Log).

        Args:
            t: simulation time, s.
            level: one of "debug", "info", "warning", "error", "fatal".
            name: the source (e.g. "planner").
            message: the text.
        """
        self._check_open()
        value = _LOG_LEVEL_VALUES.get(level)
        if value is None:
            raise ValueError(
                f"/log: unknown level {level!r}; levels are {', '.join(LOG_LEVELS)}"
            )
        topic = "/log"
        time_ns = self._time_ns(topic, t)
        record = Log(level=value, name=name, message=message)
        _set_stamp(record.timestamp, time_ns)
        self._write_protobuf(topic, time_ns, record)

    # ---- JSON messages ------------------------------------------------------------
    def json(self, topic: str, t: float, payload: dict) -> None:
        """A JSON message on one of ``JSON_TOPICS`` (schema in the file).

        The payload is not validated against the schema (speed).  An optional
        field of the topic's schema whose value is None or a non-finite number is
        left out (the schemas have no null type: Foxglove cannot read one); NaN
        and infinities elsewhere are written as null, numpy scalars and arrays as
        numbers and lists.

        Args:
            topic: a key of ``sono_drake.logs.schemas.JSON_TOPICS``.
            t: simulation time, s.
            payload: the message.
        """
        self._check_open()
        time_ns = self._time_ns(topic, t)
        channel = self._json_channel(topic)
        absent = [
            name
            for name in _OPTIONAL_FIELDS[topic]
            if name in payload and _finite_or_none(payload[name]) is None
        ]
        if absent:
            payload = {k: v for k, v in payload.items() if k not in absent}
        self._write(channel, time_ns, encode_json(payload))


# ---- scene entities -------------------------------------------------------------
def mesh_entity(
    entity_id: str,
    frame_id: str,
    vertices: np.ndarray,
    faces: np.ndarray,
    rgba: Sequence[float],
    frame_locked: bool = True,
) -> SceneEntity:
    """A triangle mesh as a foxglove.SceneEntity (one TriangleListPrimitive).

    Args:
        entity_id: the entity's id on its topic.
        frame_id: the frame the vertices are in (e.g. "B" for the phantom).
        vertices: (n, 3) vertex positions, metres.
        faces: (m, 3) vertex indices per triangle.
        rgba: colour, four numbers in [0, 1].
        frame_locked: move with ``frame_id`` when its transform changes.
    """
    vertices = np.asarray(vertices, float)
    faces = np.asarray(faces)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ValueError(
            f"mesh {entity_id}: vertices must be (n, 3), got {vertices.shape}"
        )
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"mesh {entity_id}: faces must be (m, 3), got {faces.shape}")
    if faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise ValueError(
            f"mesh {entity_id}: face indices must lie in 0..{len(vertices) - 1}"
        )
    entity = SceneEntity(id=entity_id, frame_id=frame_id, frame_locked=frame_locked)
    triangles = entity.triangles.add()
    triangles.pose.orientation.w = 1.0
    triangles.points.extend(Point3(x=x, y=y, z=z) for x, y, z in vertices.tolist())
    triangles.indices.extend(faces.astype(np.int64).ravel().tolist())
    triangles.color.CopyFrom(_color(rgba))
    return entity


def lines_entity(
    entity_id: str,
    frame_id: str,
    polylines: Sequence[np.ndarray],
    rgba_per_line: Sequence[Sequence[float]],
    thickness_m: float,
    frame_locked: bool = True,
) -> SceneEntity:
    """Polylines as a foxglove.SceneEntity (one LINE_STRIP LinePrimitive each).

    Args:
        entity_id: the entity's id on its topic.
        frame_id: the frame the points are in.
        polylines: (k, 3) point arrays, metres.
        rgba_per_line: one colour (four numbers in [0, 1]) per polyline.
        thickness_m: line thickness in the scene, metres (not screen pixels).
        frame_locked: move with ``frame_id`` when its transform changes.
    """
    if len(rgba_per_line) != len(polylines):
        raise ValueError(
            f"lines {entity_id}: {len(polylines)} polylines but "
            f"{len(rgba_per_line)} colours"
        )
    entity = SceneEntity(id=entity_id, frame_id=frame_id, frame_locked=frame_locked)
    for points, rgba in zip(polylines, rgba_per_line, strict=True):
        points = np.asarray(points, float)
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(
                f"lines {entity_id}: a polyline must be (k, 3), got {points.shape}"
            )
        line = entity.lines.add(
            type=LinePrimitive.LINE_STRIP, thickness=thickness_m, scale_invariant=False
        )
        line.pose.orientation.w = 1.0
        line.points.extend(Point3(x=x, y=y, z=z) for x, y, z in points.tolist())
        line.color.CopyFrom(_color(rgba))
    return entity


# ---- encoding helpers -----------------------------------------------------------
def _check_metadata(name: str, data: dict[str, str]) -> None:
    if name == LOG_END_RECORD:
        raise ValueError(f"metadata name {name!r} is reserved for close()")
    for key, value in data.items():
        if not isinstance(key, str) or not isinstance(value, str):
            raise ValueError(
                f"metadata {name!r}: keys and values must be strings, got "
                f"{key!r}: {value!r}"
            )


def encode_json(payload: dict) -> bytes:
    """UTF-8 JSON of ``payload``; NaN / +-inf -> null, numpy values -> plain ones."""
    try:
        text = json_module.dumps(
            payload, allow_nan=False, separators=(",", ":"), default=_plain
        )
    except ValueError:  # a non-finite float somewhere: the slow path, rarely taken
        text = json_module.dumps(
            _finite_or_none(payload), allow_nan=False, separators=(",", ":")
        )
    return text.encode("utf-8")


def _plain(value):
    """json ``default`` hook: numpy arrays and scalars as lists and numbers."""
    if isinstance(value, np.ndarray | np.generic):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def _finite_or_none(value):
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {key: _finite_or_none(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [_finite_or_none(item) for item in value]
    if isinstance(value, np.ndarray | np.generic):
        return _finite_or_none(value.tolist())
    return value


def _set_stamp(stamp, time_ns: int) -> None:
    stamp.seconds, stamp.nanos = divmod(time_ns, 1_000_000_000)


def _color(rgba: Sequence[float]) -> Color:
    if len(rgba) != 4:
        raise ValueError(f"a colour is 4 numbers (r, g, b, a), got {rgba!r}")
    r, g, b, a = (float(c) for c in rgba)
    return Color(r=r, g=g, b=b, a=a)


def _set_translation_rotation(translation, rotation, X: np.ndarray) -> None:
    """Fill a Vector3 / Point3 and a Quaternion from a 4 x 4 pose."""
    X = np.asarray(X, float)
    if X.shape != (4, 4):
        raise ValueError(f"a pose must be a 4 x 4 matrix, got shape {X.shape}")
    rows = X.tolist()
    translation.x, translation.y, translation.z = rows[0][3], rows[1][3], rows[2][3]
    rotation.x, rotation.y, rotation.z, rotation.w = quaternion_xyzw(rows)


def quaternion_xyzw(R) -> tuple[float, float, float, float]:
    """Unit quaternion (x, y, z, w), w >= 0, of a rotation matrix.

    ``R`` is a 3 x 3 (or the top-left block of a 4 x 4) rotation, as an array or
    nested lists.  Shepperd's method: the largest of the four squared components
    is taken from the diagonal, the others from off-diagonal sums, so the result
    is accurate for every angle.
    """
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = (row[:3] for row in R[:3])
    trace = r00 + r11 + r22
    if trace > 0.0:
        s = 2.0 * math.sqrt(1.0 + trace)  # s = 4 w
        w, x, y, z = 0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s
    elif r00 > r11 and r00 > r22:
        s = 2.0 * math.sqrt(1.0 + r00 - r11 - r22)  # s = 4 x
        w, x, y, z = (r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s
    elif r11 > r22:
        s = 2.0 * math.sqrt(1.0 + r11 - r00 - r22)  # s = 4 y
        w, x, y, z = (r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s
    else:
        s = 2.0 * math.sqrt(1.0 + r22 - r00 - r11)  # s = 4 z
        w, x, y, z = (r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s
    norm = math.sqrt(w * w + x * x + y * y + z * z)
    if w < 0.0:
        norm = -norm
    return x / norm, y / norm, z / norm, w / norm

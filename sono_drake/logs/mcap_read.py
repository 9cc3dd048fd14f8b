"""Read a sono_drake MCAP log back: a summary, and the messages of one topic.

Every reader scans the file's records in order instead of trusting its summary
section, so a log whose writer was killed (no summary, no footer, maybe a chunk cut
in half) still gives every complete chunk written before the cut; ``summarize_log``
says whether the file was finished (``valid``) and, if not, where reading stopped.
Times come back as simulation seconds (log time / 1e9).
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np
from mcap.records import Channel, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.well_known import MessageEncoding

from sono_drake.errors import SonoDrakeError

_MAGIC = b"\x89MCAP0\r\n"


class LogReadError(SonoDrakeError):
    """A log file that is missing or is no MCAP file."""


class TruncatedLogWarning(UserWarning):
    """A log without footer: the messages before the cut were read."""


class _Scan:
    """One pass over a file's records, tolerant of a cut at the end.

    Iterating yields ``(schema, channel, message)`` for every message (optionally
    only those of ``topics``); afterwards ``header``, ``footer``, ``metadata``,
    ``channels`` and ``problem`` (why reading stopped early, or None) are set.
    """

    def __init__(self, path: str | Path, topics: Iterable[str] | None = None) -> None:
        self.path = Path(path)
        self.topics = None if topics is None else set(topics)
        self.header: Header | None = None
        self.footer: Footer | None = None
        self.metadata: list[Metadata] = []
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.problem: str | None = None
        _check_is_mcap(self.path)

    def __iter__(self) -> Iterator[tuple[Schema | None, Channel, Message]]:
        with open(self.path, "rb") as stream:
            records = StreamReader(stream).records
            while True:
                try:
                    record = next(records)
                except StopIteration:
                    break
                # A cut file ends in any of a dozen ways (short read, bad length,
                # a chunk that does not decompress, no closing magic): every one
                # means "nothing more to read", so all are caught here.
                except Exception as error:
                    self.problem = _describe_cut(error, self.footer is not None)
                    break
                if isinstance(record, Message):
                    channel = self.channels.get(record.channel_id)
                    if channel is None:
                        continue
                    if self.topics is None or channel.topic in self.topics:
                        yield self.schemas.get(channel.schema_id), channel, record
                elif isinstance(record, Channel):
                    self.channels[record.id] = record
                elif isinstance(record, Schema):
                    self.schemas[record.id] = record
                elif isinstance(record, Metadata):
                    self.metadata.append(record)
                elif isinstance(record, Header):
                    self.header = record
                elif isinstance(record, Footer):
                    self.footer = record
        if self.footer is None and self.problem is None:
            self.problem = "the file ends before its footer"

    @property
    def valid(self) -> bool:
        return self.footer is not None and self.problem is None

    def warn_if_truncated(self) -> None:
        if not self.valid:
            warnings.warn(
                f"{self.path}: {self.problem}; read the messages before it",
                TruncatedLogWarning,
                stacklevel=3,
            )


def _check_is_mcap(path: Path) -> None:
    if not path.exists():
        raise LogReadError(f"log {path} does not exist")
    if path.is_dir():
        raise LogReadError(f"log {path} is a folder, not an MCAP file")
    try:
        with open(path, "rb") as stream:
            magic = stream.read(len(_MAGIC))
    except OSError as error:  # no read permission, a device error
        raise LogReadError(f"cannot read log {path}: {error.strerror}") from None
    if magic != _MAGIC:
        raise LogReadError(f"{path} is not an MCAP file (no MCAP magic at its start)")


def _describe_cut(error: Exception, after_footer: bool) -> str:
    if after_footer:
        return "the closing magic after the footer is missing or damaged"
    reason = str(error) or type(error).__name__
    return f"the file is cut short (no footer; reading stopped at: {reason})"


def summarize_log(path: str | Path) -> dict:
    """Topics, metadata and completeness of a log.

    Returns:
        {"path", "valid": finished with summary section and footer, "has_summary",
        "problem": why reading stopped early (None when valid), "library",
        "message_count", "topics": [{"topic", "schema_name", "message_encoding",
        "count", "first_time_s", "last_time_s"}] in channel order, "metadata":
        [{"name", "data": {key: value}}] in file order}.

    Raises:
        LogReadError: the file is missing or is no MCAP file.
    """
    scan = _Scan(path)
    counts: dict[int, int] = {}
    first_ns: dict[int, int] = {}
    last_ns: dict[int, int] = {}
    for _, channel, message in scan:
        key = channel.id
        counts[key] = counts.get(key, 0) + 1
        first_ns[key] = min(first_ns.get(key, message.log_time), message.log_time)
        last_ns[key] = max(last_ns.get(key, message.log_time), message.log_time)
    topics = []
    for channel in scan.channels.values():
        schema = scan.schemas.get(channel.schema_id)
        count = counts.get(channel.id, 0)
        topics.append(
            {
                "topic": channel.topic,
                "schema_name": schema.name if schema is not None else "",
                "message_encoding": channel.message_encoding,
                "count": count,
                "first_time_s": first_ns[channel.id] / 1e9 if count else None,
                "last_time_s": last_ns[channel.id] / 1e9 if count else None,
            }
        )
    return {
        "path": str(scan.path),
        "valid": scan.valid,
        "has_summary": scan.footer is not None and scan.footer.summary_start != 0,
        "problem": scan.problem,
        "library": scan.header.library if scan.header is not None else None,
        "message_count": sum(counts.values()),
        "topics": topics,
        "metadata": [
            {"name": record.name, "data": dict(record.metadata)}
            for record in scan.metadata
        ],
    }


def read_json_topics(
    path: str | Path, topics: Iterable[str]
) -> dict[str, list[tuple[float, dict]]]:
    """The messages of several JSON topics in one pass: topic -> [(t_s, payload)].

    A topic the log lacks maps to an empty list.  Warns (TruncatedLogWarning) when
    the file was not finished.

    Raises:
        LogReadError: a missing / non-MCAP file, or a topic that is not JSON (its
            encoding, or a message that is not a JSON object).
    """
    topics = list(topics)
    scan = _Scan(path, topics)
    out: dict[str, list[tuple[float, dict]]] = {topic: [] for topic in topics}
    for _, channel, message in scan:
        if channel.message_encoding != MessageEncoding.JSON:
            raise LogReadError(
                f"{scan.path}: {channel.topic} is {channel.message_encoding}-encoded, "
                "not JSON"
            )
        try:
            payload = json.loads(message.data)
        except (UnicodeDecodeError, json.JSONDecodeError) as error:
            raise LogReadError(
                f"{scan.path}: a {channel.topic} message is not valid JSON ({error})"
            ) from None
        if not isinstance(payload, dict):
            raise LogReadError(
                f"{scan.path}: a {channel.topic} message is a JSON "
                f"{type(payload).__name__}, not an object"
            )
        out[channel.topic].append((message.log_time / 1e9, payload))
    scan.warn_if_truncated()
    return out


def read_json_topic(path: str | Path, topic: str) -> list[tuple[float, dict]]:
    """[(t_s, payload)] of one JSON topic, in file order (see read_json_topics)."""
    return read_json_topics(path, [topic])[topic]


def read_protobuf_topic(path: str | Path, topic: str) -> list[tuple[float, object]]:
    """[(t_s, message)] of one protobuf topic, decoded with the schema in the file.

    Messages are instances of classes built from the file's FileDescriptorSet by
    ``mcap_protobuf.decoder`` (same fields as the foxglove_schemas_protobuf ones).
    Warns (TruncatedLogWarning) when the file was not finished.

    Raises:
        LogReadError: a missing / non-MCAP file, or a topic that is not protobuf.
    """
    from mcap_protobuf.decoder import DecoderFactory

    factory = DecoderFactory()
    decoders: dict[int, object] = {}
    scan = _Scan(path, [topic])
    out = []
    for schema, channel, message in scan:
        decoder = decoders.get(channel.id)
        if decoder is None:
            decoder = factory.decoder_for(channel.message_encoding, schema)
            if decoder is None:
                raise LogReadError(
                    f"{scan.path}: {topic} is {channel.message_encoding}-encoded, "
                    "not protobuf"
                )
            decoders[channel.id] = decoder
        out.append((message.log_time / 1e9, decoder(message.data)))
    scan.warn_if_truncated()
    return out


def log_files(paths: list[str]) -> list[Path]:
    """The log.mcap files of ``paths``: files as named, a run folder's log.mcap,
    or every log.mcap one level down (the trial folders of a ``sono-drake
    trials`` folder).  Raises FileNotFoundError for a path with none."""
    files = []
    for name in paths:
        path = Path(name)
        if path.is_file():
            files.append(path)
        elif (path / "log.mcap").is_file():
            files.append(path / "log.mcap")
        elif path.is_dir():
            found = sorted(path.glob("*/log.mcap"))
            if not found:
                raise FileNotFoundError(f"{path}: no log.mcap in it or its folders")
            files.extend(found)
        else:
            raise FileNotFoundError(f"{path}: no such file or folder")
    return files


def pose_matrix(rotation, translation) -> np.ndarray:
    """4x4 transform from a decoded Foxglove quaternion (x, y, z, w fields) and a
    translation / position (x, y, z): the inverse of what ``McapLog`` writes."""
    from scipy.spatial.transform import Rotation

    X = np.eye(4)
    X[:3, :3] = Rotation.from_quat(
        [rotation.x, rotation.y, rotation.z, rotation.w]
    ).as_matrix()
    X[:3, 3] = [translation.x, translation.y, translation.z]
    return X

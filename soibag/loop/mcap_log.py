"""A run's log as MCAP with ROS 2 messages: what :class:`~soibag.loop.RunRecorder` writes
for a ``.mcap`` path, and reads back.

The file follows MCAP's ``ros2`` profile: CDR-encoded messages whose schemas are ROS 2
message definitions in ``ros2msg`` form (the definition, then each type it uses after a
line of 80 ``=`` and ``MSG: package/Type``, as ``ros2 bag`` writes them), so Foxglove and
the ROS 2 tools read it without conversion.  The definitions below are those of ROS 2
(``builtin_interfaces``, ``std_msgs``, ``geometry_msgs``, ``sensor_msgs``; the same from
Humble to Kilted) field for field, their comments left out.

Every record of the run (the JSON line a ``.jsonl`` recorder writes) is on
:data:`RECORD_TOPIC`, so a replay rebuilds the same report from either format; the other
topics (:data:`TOPICS`) show the run in a viewer.  The messages of each record make one
chunk (zstd-compressed), written and flushed to the operating system before the next
record, so a recorder that is never closed (a crash, a kill) leaves a file that reads back
up to its last complete chunk: every record written before the kill but the one being
written.  The messages are encoded here, not by a generic encoder, to keep the cost of a
frame well under a millisecond (``soibag bench kernels --only record``); the tests decode
them with ``mcap-ros2-support`` and with ROS 2's own definitions.

Requires the ``mcap`` extra (``pip install "soibag[mcap]"``: the ``mcap`` and
``mcap-ros2-support`` packages), imported when a file is opened.
"""

from __future__ import annotations

import importlib
import logging
import struct
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import IO, Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

__all__ = [
    "FRAME_ID",
    "MCAP_MAGIC",
    "RECORD_TOPIC",
    "TOPICS",
    "McapRecords",
    "McapRunLog",
    "is_mcap",
    "msg_definition",
    "read_mcap_records",
    "require_mcap",
]

FloatArray = NDArray[np.float64]

logger = logging.getLogger(__name__)

#: The first bytes of every MCAP file.
MCAP_MAGIC = b"\x89MCAP0\r\n"
#: The frame of every message (the loop's world frame, SI units).
FRAME_ID = "world"
#: The topic carrying every record as its JSON text (``std_msgs/msg/String``).
RECORD_TOPIC = "/soibag/record"

#: Topic -> ROS 2 message type of everything the log holds.
TOPICS: Mapping[str, str] = MappingProxyType(
    {
        RECORD_TOPIC: "std_msgs/msg/String",
        "/soibag/rim_cloud": "sensor_msgs/msg/PointCloud2",
        "/soibag/keypoints": "geometry_msgs/msg/PoseArray",
        "/soibag/x_dagger": "geometry_msgs/msg/PoseArray",
        "/soibag/x_star": "geometry_msgs/msg/PoseArray",
        "/soibag/bottom_outline": "geometry_msgs/msg/PoseArray",
        "/soibag/plan": "geometry_msgs/msg/PoseArray",
        "/soibag/left/pose": "geometry_msgs/msg/PoseStamped",
        "/soibag/right/pose": "geometry_msgs/msg/PoseStamped",
        "/soibag/left/command": "geometry_msgs/msg/TwistStamped",
        "/soibag/right/command": "geometry_msgs/msg/TwistStamped",
        "/soibag/phase": "std_msgs/msg/String",
        "/soibag/verdict": "std_msgs/msg/String",
    }
)

# ROS 2's definitions (package/Type -> its fields), comments left out
_FIELDS: Mapping[str, str] = MappingProxyType(
    {
        "builtin_interfaces/Time": "int32 sec\nuint32 nanosec\n",
        "std_msgs/Header": "builtin_interfaces/Time stamp\nstring frame_id\n",
        "std_msgs/String": "string data\n",
        "geometry_msgs/Point": "float64 x\nfloat64 y\nfloat64 z\n",
        "geometry_msgs/Vector3": "float64 x\nfloat64 y\nfloat64 z\n",
        "geometry_msgs/Quaternion": "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n",
        "geometry_msgs/Pose": "Point position\nQuaternion orientation\n",
        "geometry_msgs/PoseArray": "std_msgs/Header header\nPose[] poses\n",
        "geometry_msgs/PoseStamped": "std_msgs/Header header\nPose pose\n",
        "geometry_msgs/Twist": "Vector3 linear\nVector3 angular\n",
        "geometry_msgs/TwistStamped": "std_msgs/Header header\nTwist twist\n",
        "sensor_msgs/PointField": (
            "uint8 INT8 = 1\nuint8 UINT8 = 2\nuint8 INT16 = 3\nuint8 UINT16 = 4\n"
            "uint8 INT32 = 5\nuint8 UINT32 = 6\nuint8 FLOAT32 = 7\nuint8 FLOAT64 = 8\n"
            "string name\nuint32 offset\nuint8 datatype\nuint32 count\n"
        ),
        "sensor_msgs/PointCloud2": (
            "std_msgs/Header header\nuint32 height\nuint32 width\nPointField[] fields\n"
            "bool is_bigendian\nuint32 point_step\nuint32 row_step\nuint8[] data\n"
            "bool is_dense\n"
        ),
    }
)
_PRIMITIVES = frozenset({
    "bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16",
    "int32", "uint32", "int64", "uint64", "string", "wstring",
})  # fmt: skip
_EXTRA = 'the "mcap" extra: pip install "soibag[mcap]" (the mcap and mcap-ros2-support packages)'


def require_mcap() -> None:
    """Check that the packages the MCAP log needs are installed.

    Raises
    ------
    ImportError
        ``mcap`` or ``mcap-ros2-support`` is missing; the message names the extra.
    """
    for module in ("mcap.writer", "mcap.stream_reader", "mcap_ros2.decoder"):
        try:
            importlib.import_module(module)
        except ImportError as exc:
            raise ImportError(f"an MCAP run log needs {_EXTRA}; {exc}") from exc


def _dependencies(name: str) -> list[str]:
    """The message types the fields of ``name`` use, as ``package/Type``, sorted."""
    package = name.split("/")[0]
    deps = set()
    for line in _FIELDS[name].splitlines():
        kind = line.split()[0].split("[")[0]
        if "=" in line or kind in _PRIMITIVES:
            continue
        deps.add(kind if "/" in kind else f"{package}/{kind}")
    return sorted(deps)


def msg_definition(datatype: str) -> str:
    """The ``ros2msg`` schema of a message type the log uses, as ``ros2 bag`` writes one.

    Parameters
    ----------
    datatype : str
        ``"package/msg/Type"`` (a value of :data:`TOPICS`) or ``"package/Type"``.

    Returns
    -------
    str
        The type's fields, then each type it uses (depth first, each once) after a line
        of 80 ``=`` and ``MSG: package/Type``.

    Raises
    ------
    ValueError
        A type the log does not use.
    """
    name = datatype.replace("/msg/", "/")
    if name not in _FIELDS:
        raise ValueError(
            f"datatype {datatype!r} is not one of the log's message types: "
            f"{', '.join(sorted({*TOPICS.values()}))}"
        )
    seen: set[str] = set()

    def text(of: str) -> str:
        out = _FIELDS[of]
        for dep in _dependencies(of):
            if dep not in seen:
                seen.add(dep)
                out += "\n" + "=" * 80 + f"\nMSG: {dep}\n" + text(dep)
        return out

    return text(name)


def is_mcap(path: str | Path) -> bool:
    """Whether the file at ``path`` starts with MCAP's magic bytes.

    Parameters
    ----------
    path : str or Path
        An existing file.
    """
    with Path(path).open("rb") as fh:
        return fh.read(len(MCAP_MAGIC)) == MCAP_MAGIC


class _Cdr:
    """One message in little-endian CDR (XCDR1, as ROS 2 publishes): the encapsulation
    header, then each field aligned to its own size from the end of that header."""

    __slots__ = ("buf",)

    def __init__(self) -> None:
        self.buf = bytearray(b"\x00\x01\x00\x00")

    def align(self, size: int) -> None:
        self.buf += bytes(-(len(self.buf) - 4) % size)

    def u8(self, value: int) -> None:
        self.buf.append(value)

    def u32(self, value: int) -> None:
        self.align(4)
        self.buf += _U32.pack(value)

    def string(self, text: str) -> None:
        data = text.encode("utf-8")
        self.u32(len(data) + 1)
        self.buf += data + b"\x00"

    def header(self, stamp: int) -> None:
        """``std_msgs/Header``: the stamp (UNIX time, ns) and :data:`FRAME_ID`."""
        self.buf += _TIME.pack(*divmod(stamp, 1_000_000_000)) + _FRAME

    def float64(self, values: FloatArray) -> None:
        if values.size:
            self.align(8)
            self.buf += values.astype("<f8", copy=False).tobytes()


_U32 = struct.Struct("<I")
_TIME = struct.Struct("<iI")  # builtin_interfaces/Time at offset 0: no padding
_FRAME = _U32.pack(len(FRAME_ID) + 1) + FRAME_ID.encode() + b"\x00"  # at offset 8


def _pose_array(stamp: int, points: Any) -> bytes:
    """``geometry_msgs/PoseArray``: keypoints (rows, m) with the identity orientation."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    poses = np.zeros((pts.shape[0], 7))
    poses[:, :3] = pts
    poses[:, 6] = 1.0  # quaternion (x, y, z, w) = (0, 0, 0, 1)
    c = _Cdr()
    c.header(stamp)
    c.u32(pts.shape[0])
    c.float64(poses)
    return bytes(c.buf)


def _stamped(stamp: int, values: FloatArray) -> bytes:
    """``PoseStamped`` (position, quaternion) or ``TwistStamped`` (linear, angular)."""
    c = _Cdr()
    c.header(stamp)
    c.float64(values)
    return bytes(c.buf)


def _point_cloud(stamp: int, cloud: FloatArray) -> bytes:
    """``sensor_msgs/PointCloud2``: an unordered cloud, fields x, y, z float32."""
    data = np.ascontiguousarray(cloud, dtype="<f4").tobytes()
    n = cloud.shape[0]
    c = _Cdr()
    c.header(stamp)
    c.u32(1)  # height
    c.u32(n)  # width
    c.u32(3)
    for offset, name in enumerate("xyz"):
        c.string(name)
        c.u32(4 * offset)
        c.u8(7)  # PointField.FLOAT32
        c.u32(1)
    c.u8(0)  # is_bigendian
    c.u32(12)  # point_step
    c.u32(12 * n)  # row_step
    c.u32(len(data))
    c.buf += data
    c.u8(1)  # is_dense: the loop's clouds are finite
    return bytes(c.buf)


def _string(text: str) -> bytes:
    """``std_msgs/String``."""
    c = _Cdr()
    c.string(text)
    return bytes(c.buf)


class McapRunLog:
    """Writes a run's records to an MCAP file as ROS 2 messages (see the module's notes).

    Used by :class:`~soibag.loop.RunRecorder` for a ``.mcap`` path; each record goes to
    :data:`RECORD_TOPIC` as the given JSON text, and what it holds to the topics of
    :data:`TOPICS`, all in :data:`FRAME_ID` and stamped with the wall-clock time at which
    the record was written (UNIX time, ns; one stamp for all the messages of a record,
    increasing monotonically through the run).  The messages of each record are one
    chunk (zstd-compressed), written and flushed to the operating system before
    :meth:`write` returns.

    Parameters
    ----------
    path : str or Path
        The file to write (truncated).

    Raises
    ------
    ImportError
        The ``mcap`` extra is not installed.
    """

    def __init__(self, path: str | Path) -> None:
        require_mcap()
        from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer

        self.path = Path(path)
        self._fh: IO[bytes] = self.path.open("wb")
        # a chunk is closed by flush() after each record; the size only bounds a huge one
        self._writer = Writer(self._fh, chunk_size=4 * 2**20, compression=CompressionType.ZSTD)
        self._writer.start(profile="ros2", library=f"soibag {LIBRARY_IDENTIFIER}")
        schemas = {t: self._writer.register_schema(t, "ros2msg", msg_definition(t).encode())
                   for t in sorted(set(TOPICS.values()))}  # fmt: skip
        self._channels = {topic: self._writer.register_channel(topic, "cdr", schemas[t])
                          for topic, t in TOPICS.items()}  # fmt: skip
        self._count = 0
        self._wall0 = time.time_ns()
        self._perf0 = time.perf_counter_ns()
        self._writer.flush()  # type: ignore[no-untyped-call]

    def _send(self, topic: str, data: bytes, stamp: int, seq: int = 0) -> None:
        self._writer.add_message(self._channels[topic], log_time=stamp, data=data,
                                 publish_time=stamp, sequence=seq)  # fmt: skip

    def write(
        self,
        record: Mapping[str, Any],
        text: str,
        *,
        cloud: FloatArray | None = None,
        verdict: str | None = None,
    ) -> None:
        """Write one record and what it holds as one chunk, then flush the file.

        Parameters
        ----------
        record : mapping
            The record (``"type"``: ``start``, ``plan``, ``step``, ``final``, ``end`` or
            any other, which goes to :data:`RECORD_TOPIC` only), JSON-serialisable.
        text : str
            Its JSON text, written to :data:`RECORD_TOPIC` as it is.
        cloud : ndarray, shape (N, 3), optional
            The rim cloud the record's estimate was tracked from, world frame, m
            (``/soibag/rim_cloud``, float32).
        verdict : str, optional
            JSON text for ``/soibag/verdict`` (with the ``end`` record).
        """
        stamp = self._wall0 + time.perf_counter_ns() - self._perf0
        kind = record.get("type")
        if cloud is not None:
            self._send("/soibag/rim_cloud", _point_cloud(stamp, cloud), stamp)
        if kind in ("start", "step", "final"):
            for key, topic in _RINGS:
                if record.get(key) is not None:
                    self._send(topic, _pose_array(stamp, record[key]), stamp)
        if kind == "plan" and record.get("plan", {}).get("waypoints") is not None:
            self._send("/soibag/plan", _pose_array(stamp, record["plan"]["waypoints"]), stamp)
        if kind == "step":
            r = np.asarray(record["poses"], dtype=np.float64)
            u = np.asarray(record["command"], dtype=np.float64)
            quats = Rotation.from_rotvec([r[3:6], r[9:12]]).as_quat()  # (x, y, z, w)
            for i, arm in enumerate(("left", "right")):
                pose = np.r_[r[6 * i : 6 * i + 3], quats[i]]
                self._send(f"/soibag/{arm}/pose", _stamped(stamp, pose), stamp)
                self._send(f"/soibag/{arm}/command", _stamped(stamp, u[6 * i : 6 * i + 6]), stamp)
            self._send("/soibag/phase", _string(str(record["phase"])), stamp)
        if verdict is not None:
            self._send("/soibag/verdict", _string(verdict), stamp)
        self._count += 1
        self._send(RECORD_TOPIC, _string(text), stamp, self._count)
        self._writer.flush()  # type: ignore[no-untyped-call]

    def close(self) -> None:
        """Finish the file (its summary and footer) and close it; a no-op when closed."""
        if not self._fh.closed:
            self._writer.finish()  # type: ignore[no-untyped-call]
            self._fh.close()


# the keypoint rings a record may hold, and their topics
_RINGS = (("x0", "/soibag/keypoints"), ("estimate", "/soibag/keypoints"),
          ("x_dagger", "/soibag/x_dagger"), ("x_star", "/soibag/x_star"),
          ("bottom_vertices", "/soibag/bottom_outline"))  # fmt: skip


@dataclass(frozen=True)
class McapRecords:
    """What :func:`read_mcap_records` read from a file.

    Attributes
    ----------
    texts : tuple of str
        The JSON text of each record on :data:`RECORD_TOPIC`, in the order written.
    complete : bool
        The file ends with MCAP's footer: the recorder was closed.
    problem : str
        Why reading stopped before the footer (``""`` when complete).
    """

    texts: tuple[str, ...]
    complete: bool
    problem: str


def read_mcap_records(path: str | Path) -> McapRecords:
    """Read the records of an MCAP run log, in the order written, up to any cut.

    The file is read from its start, chunk by chunk (its index is not needed), so a file
    whose recorder was never closed or that was cut short gives every record of its
    complete chunks.

    Parameters
    ----------
    path : str or Path
        A file written by :class:`McapRunLog`.

    Returns
    -------
    McapRecords

    Raises
    ------
    ImportError
        The ``mcap`` extra is not installed.
    ValueError
        The file is not MCAP, or it is whole and has no :data:`RECORD_TOPIC` channel of
        ``std_msgs/msg/String`` (not a soibag run log).
    """
    require_mcap()
    from mcap.exceptions import EndOfFile
    from mcap.records import Channel, Footer, Message, Schema
    from mcap.stream_reader import StreamReader
    from mcap_ros2.decoder import DecoderFactory

    path = Path(path)
    if not is_mcap(path):
        raise ValueError(f"{path}: not an MCAP file (it does not start with MCAP's magic bytes)")
    texts: list[str] = []
    schemas: dict[int, Any] = {}
    channel: int | None = None
    decode: Any = None
    complete, problem, refused = False, "", ""
    with path.open("rb") as fh:
        try:
            for rec in StreamReader(fh, validate_crcs=True).records:
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Channel) and rec.topic == RECORD_TOPIC:
                    schema = schemas.get(rec.schema_id)
                    decode = None if schema is None else DecoderFactory().decoder_for(
                        rec.message_encoding, schema)
                    if schema is None or schema.name != TOPICS[RECORD_TOPIC] or decode is None:
                        found = "none" if schema is None else schema.name
                        refused = (f"{RECORD_TOPIC} is not a CDR std_msgs/msg/String channel "
                                   f"(schema {found}, encoding {rec.message_encoding!r})")
                        break
                    channel = rec.id
                elif isinstance(rec, Message) and rec.channel_id == channel:
                    texts.append(str(decode(rec.data).data))
                elif isinstance(rec, Footer):
                    complete = True
        except EndOfFile:
            problem = "it ends inside a record"
        except Exception as exc:  # a damaged stream: what came before it stands
            problem = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
    if refused:
        raise ValueError(f"{path}: {refused}: not a soibag run log")
    if complete and channel is None:
        raise ValueError(f"{path}: no {RECORD_TOPIC} channel: not a soibag run log")
    return McapRecords(tuple(texts), complete, problem)

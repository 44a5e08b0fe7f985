"""rmw_zenoh's names on Zenoh, sans IO: topic key expressions, liveliness tokens, QoS text,
entity GIDs and the per-sample attachment.

The formats are those of ``rmw_zenoh_cpp`` as released for ROS 2 Jazzy (0.2 and later) and
Rolling, described in its ``docs/design.md`` ("Topic and Service name mapping to Zenoh key
expressions", "Graph Cache", "Publishers") and implemented in
``rmw_zenoh_cpp/src/detail/liveliness_utils.cpp`` (``TopicInfo``, ``Entity``,
``qos_to_keyexpr``, ``mangle_name``) and ``attachment_helpers.cpp`` (``AttachmentData``):

- a topic's samples go to ``<domain_id>/<fully qualified name without its leading />/<DDS type
  name>/<RIHS01 type hash>``, e.g.
  ``0/chatter/std_msgs::msg::dds_::String_/RIHS01_df66…1a18``;
- a node declares ``@ros2_lv/<domain_id>/<session zid>/<node id>/<node id>/NN/<enclave>/
  <namespace>/<node name>``, each of its publishers ``@ros2_lv/<domain_id>/<zid>/<node id>/
  <entity id>/MP/<enclave>/<namespace>/<node name>/<topic>/<DDS type>/<type hash>/<qos>``, where
  enclave, namespace and topic are "mangled" (every ``/`` → ``%``, so the empty namespace ``/``
  is ``%``);
- each sample carries an attachment serialised as zenoh-ext does it: the sequence number (int64,
  8 bytes little endian, from 1), the source timestamp (int64 ns since the UNIX epoch, 8 bytes
  little endian) and the publisher's GID (16 bytes, behind its LEB128 length, i.e. one byte
  ``0x10``): 33 bytes;
- an entity's GID is the XXH3-128 hash of its liveliness key, the low 64 bits then the high 64
  bits, each little endian.
"""

from __future__ import annotations

import re
import struct
from dataclasses import dataclass
from enum import IntEnum

from bridge.errors import ConfigError, ProtocolError

ADMIN_SPACE = "@ros2_lv"
GID_SIZE = 16
ATTACHMENT_SIZE = 8 + 8 + 1 + GID_SIZE
_ATT = struct.Struct("<qqB")


class Reliability(IntEnum):
    """rmw_qos_reliability_policy_e."""

    SYSTEM_DEFAULT = 0
    RELIABLE = 1
    BEST_EFFORT = 2


class Durability(IntEnum):
    """rmw_qos_durability_policy_e."""

    SYSTEM_DEFAULT = 0
    TRANSIENT_LOCAL = 1
    VOLATILE = 2


class History(IntEnum):
    """rmw_qos_history_policy_e."""

    SYSTEM_DEFAULT = 0
    KEEP_LAST = 1
    KEEP_ALL = 2


@dataclass(frozen=True)
class Qos:
    """The QoS a publisher announces (deadline, lifespan and liveliness stay at rmw_zenoh's
    defaults: infinite, automatic)."""

    reliability: Reliability = Reliability.RELIABLE
    durability: Durability = Durability.VOLATILE
    history: History = History.KEEP_LAST
    depth: int = 10

    def keyexpr(self) -> str:
        """``qos_to_keyexpr``: each policy that differs from rmw_zenoh's default (reliable,
        volatile, keep last 42) as its number, else empty:
        ``<rel>:<dur>:<hist>,<depth>:<deadline s>,<ns>:<lifespan s>,<ns>:<liveliness>,<s>,<ns>``."""
        rel = "" if self.reliability == Reliability.RELIABLE else str(int(self.reliability))
        dur = "" if self.durability == Durability.VOLATILE else str(int(self.durability))
        hist = "" if self.history == History.KEEP_LAST else str(int(self.history))
        depth = "" if self.depth == 42 else str(self.depth)
        return f"{rel}:{dur}:{hist},{depth}:,:,:,,"


_NAME_TOKEN = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


def check_name(name: str, what: str = "a ROS name") -> str | None:
    """What is wrong with a ROS name token (a node or frame name), or None."""
    if not _NAME_TOKEN.fullmatch(name) or len(name) > 64:
        return f"{what} must be a token [A-Za-z_][A-Za-z0-9_]* of at most 64 characters"
    return None


def check_namespace(ns: str) -> str | None:
    """What is wrong with a ROS namespace (``/`` or ``/a/b``), or None."""
    if ns == "/":
        return None
    if not ns.startswith("/") or ns.endswith("/") or len(ns) > 128:
        return "a namespace is '/' or '/a/b' (no trailing '/', at most 128 characters)"
    if not all(_NAME_TOKEN.fullmatch(p) for p in ns.split("/")[1:]):
        return "each part of a namespace must be [A-Za-z_][A-Za-z0-9_]*"
    return None


def name_token(text: str) -> str:
    """``text`` (e.g. a Motive body name, which may hold ``.`` or ``-``) as a ROS name token."""
    tok = re.sub(r"[^A-Za-z0-9_]", "_", text)
    return tok if _NAME_TOKEN.fullmatch(tok) else "_" + tok


def qualify(namespace: str, topic: str) -> str:
    """The fully qualified name of ``topic`` (relative: under ``namespace``; ``/…``: as is)."""
    why = check_namespace(namespace)
    if why is not None:
        raise ConfigError(f"{why}, got {namespace!r}")
    fq = topic if topic.startswith("/") else (namespace.rstrip("/") + "/" + topic)
    if fq == "/" or check_namespace(fq) is not None:
        raise ConfigError(f"topic {topic!r}: not a ROS topic name (parts [A-Za-z_][A-Za-z0-9_]*)")
    return fq


def mangle(name: str) -> str:
    """rmw_zenoh's ``mangle_name``: every ``/`` → ``%``."""
    return name.replace("/", "%")


def topic_keyexpr(domain_id: int, fq_topic: str, dds_type: str, type_hash: str) -> str:
    """The key expression of a topic's samples (``TopicInfo::topic_keyexpr_``)."""
    return f"{domain_id}/{fq_topic.strip('/')}/{dds_type}/{type_hash}"


@dataclass(frozen=True)
class NodeName:
    """Where a node sits in the ROS graph."""

    domain_id: int
    zid: str  # the Zenoh session id as Zenoh prints it (lowercase hex)
    node_id: int
    namespace: str = "/"
    name: str = "aerograsp"
    enclave: str = "/"

    def __post_init__(self) -> None:
        if not 0 <= self.domain_id <= 232:
            raise ConfigError(f"ROS domain id {self.domain_id} is not in [0, 232]")
        for why, v in (
            (check_namespace(self.namespace), self.namespace),
            (check_name(self.name, "a node name"), self.name),
        ):
            if why is not None:
                raise ConfigError(f"{why}, got {v!r}")
        if not re.fullmatch(r"[0-9a-f]{1,32}", self.zid):
            raise ConfigError(f"a Zenoh id is 1–32 lowercase hex digits, got {self.zid!r}")

    def _prefix(self, entity_id: int, kind: str) -> str:
        return (
            f"{ADMIN_SPACE}/{self.domain_id}/{self.zid}/{self.node_id}/{entity_id}/{kind}/"
            f"{mangle(self.enclave)}/{mangle(self.namespace)}/{self.name}"
        )

    def node_token(self) -> str:
        """The node's liveliness key (entity kind ``NN``; its entity id is its node id)."""
        return self._prefix(self.node_id, "NN")

    def publisher_token(
        self, entity_id: int, fq_topic: str, dds_type: str, type_hash: str, qos: Qos
    ) -> str:
        """A publisher's liveliness key (entity kind ``MP``)."""
        return (
            f"{self._prefix(entity_id, 'MP')}/{mangle(fq_topic)}/{dds_type}/{type_hash}/"
            f"{qos.keyexpr()}"
        )


def gid_of(liveliness_key: str) -> bytes:
    """An entity's 16-byte GID: XXH3-128 of its liveliness key, low then high 64 bits (LE)."""
    import xxhash

    return int(xxhash.xxh3_128_intdigest(liveliness_key.encode("utf-8"))).to_bytes(16, "little")


@dataclass(frozen=True)
class Attachment:
    """The attachment of each published sample."""

    sequence_number: int  # from 1, one per sample of this publisher
    source_timestamp_ns: int  # publication time, ns since the UNIX epoch
    source_gid: bytes  # the publisher's GID

    def encode(self) -> bytes:
        if len(self.source_gid) != GID_SIZE:
            raise ValueError(f"a GID has {GID_SIZE} bytes, got {len(self.source_gid)}")
        return _ATT.pack(self.sequence_number, self.source_timestamp_ns, GID_SIZE) + bytes(
            self.source_gid
        )

    @classmethod
    def decode(cls, data: bytes | bytearray | memoryview) -> Attachment:
        b = bytes(data)
        if len(b) != ATTACHMENT_SIZE:
            raise ProtocolError(f"rmw_zenoh attachment: {len(b)} bytes, expected {ATTACHMENT_SIZE}")
        seq, ts, n = _ATT.unpack_from(b)
        if n != GID_SIZE:
            raise ProtocolError(f"rmw_zenoh attachment: GID length {n}, expected {GID_SIZE}")
        return cls(seq, ts, b[_ATT.size :])

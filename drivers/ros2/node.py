"""A ROS 2 node as rmw_zenoh shows it, on a Zenoh session: a liveliness token for the node and
one per publisher, samples as CDR with rmw_zenoh's attachment (:mod:`drivers.ros2.rmw_zenoh`).

Publish-only: no graph cache, no subscriptions, no services. Zenoh calls return at once (puts are
queued by Zenoh's own threads), so publishing from the event loop is safe.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from drivers.ros2 import cdr
from drivers.ros2.rmw_zenoh import Attachment, NodeName, Qos, gid_of, qualify, topic_keyexpr
from drivers.ros2.typehash import rihs01


class RosPublisher:
    """One topic: its key expression, liveliness token, GID and sequence number."""

    def __init__(
        self, node: RosNode, entity_id: int, topic: str, msg_cls: type[Any], qos: Qos
    ) -> None:
        mt = cdr.type_of(msg_cls)
        self.msg_cls = msg_cls
        self.topic = qualify(node.name.namespace, topic)
        type_hash = rihs01(mt.name)
        self.keyexpr = topic_keyexpr(node.name.domain_id, self.topic, mt.dds_name, type_hash)
        self.token_key = node.name.publisher_token(
            entity_id, self.topic, mt.dds_name, type_hash, qos
        )
        self.gid = gid_of(self.token_key)
        self._wall_ns = node.wall_ns
        self._seq = 1
        self._pub = node.session.declare_publisher(self.keyexpr)
        self._token = node.session.liveliness().declare_token(self.token_key)

    def publish(self, msg: Any) -> None:
        if type(msg) is not self.msg_cls:
            raise TypeError(f"{self.topic} carries {self.msg_cls.__name__}, not {type(msg)}")
        att = Attachment(self._seq, self._wall_ns(), self.gid)
        self._pub.put(cdr.encode(msg), attachment=att.encode())
        self._seq += 1

    def close(self) -> None:
        self._token.undeclare()
        self._pub.undeclare()


class RosNode:
    """``name``'s liveliness token on ``session`` (node id 0; publishers get ids 1, 2, …).
    ``wall_ns`` stamps the attachments (rmw_zenoh's source timestamp: the system clock)."""

    def __init__(
        self,
        session: Any,
        domain_id: int = 0,
        namespace: str = "/",
        name: str = "aerograsp",
        wall_ns: Callable[[], int] = time.time_ns,
    ) -> None:
        self.session = session
        self.wall_ns = wall_ns
        self.name = NodeName(domain_id, str(session.info.zid()), 0, namespace, name)
        self._token = session.liveliness().declare_token(self.name.node_token())
        self._pubs: list[RosPublisher] = []

    def advertise(self, topic: str, msg_cls: type[Any], qos: Qos | None = None) -> RosPublisher:
        pub = RosPublisher(self, len(self._pubs) + 1, topic, msg_cls, qos or Qos())
        self._pubs.append(pub)
        return pub

    def close(self) -> None:
        for p in self._pubs:
            p.close()
        self._pubs.clear()
        self._token.undeclare()

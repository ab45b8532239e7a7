"""One DDS participant, ROS 2 topic names and QoS, and a thread that hands samples over.

ROS 2 topic ``/PSM1/measured_cp`` is DDS topic ``rt/PSM1/measured_cp`` (a ROS namespace
``/ns`` gives ``rt/ns/PSM1/measured_cp``). QoS follows what a ROS 2 node (the dVRK's
``dvrk_robot``) uses by default: writers are reliable, volatile, keep-last 10, which every
ROS 2 subscriber matches; readers of event topics (``operating_state``) are reliable so no
state change is lost; readers of streams (poses, joints, images) are best-effort keep-last
1, which match reliable and best-effort writers alike and never queue old data; image
readers are reliable keep-last 2, since a best-effort reader loses a multi-megabyte
sample whenever one of its UDP fragments is lost (the camera driver must then publish
reliable, as ROS 2 image_transport does by default).

Samples are taken on one dispatch thread per participant (a WaitSet over all readers), not
in Cyclone listener callbacks, which run on DDS receive threads and must stay tiny. Each
sample is handed to its reader's callback with the local ``time.monotonic()`` it arrived
at: staleness is judged on our clock, never on a remote stamp.
"""

from __future__ import annotations

import threading
import time
from typing import Any, Callable

from cyclonedds.core import GuardCondition, InstanceState, ReadCondition, SampleState, ViewState, WaitSet
from cyclonedds.domain import DomainParticipant
from cyclonedds.pub import DataWriter
from cyclonedds.qos import Policy, Qos
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic
from cyclonedds.util import duration

WRITER_QOS = Qos(
    Policy.Reliability.Reliable(duration(milliseconds=100)),
    Policy.Durability.Volatile,
    Policy.History.KeepLast(10),
)
EVENT_READER_QOS = Qos(
    Policy.Reliability.Reliable(duration(milliseconds=100)),
    Policy.Durability.Volatile,
    Policy.History.KeepLast(10),
)
IMAGE_READER_QOS = Qos(  # an image is thousands of UDP fragments: best-effort would lose most
    Policy.Reliability.Reliable(duration(milliseconds=100)),
    Policy.Durability.Volatile,
    Policy.History.KeepLast(2),
)
STREAM_READER_QOS = Qos(
    Policy.Reliability.BestEffort,
    Policy.Durability.Volatile,
    Policy.History.KeepLast(1),
)

MAX_DOMAIN_ID = 232

# Cyclone DDS configuration keeping a process on this host: loopback only, unicast
# discovery of 127.0.0.1 (no multicast on the lab network). Tests and benchmarks put it in
# CYCLONEDDS_URI before their first participant; a real robot needs the real network.
LOOPBACK_CONFIG = (
    "<CycloneDDS><Domain><General><Interfaces><NetworkInterface name=\"lo\"/></Interfaces>"
    "<AllowMulticast>false</AllowMulticast></General><Discovery><Peers><Peer address=\"127.0.0.1\"/>"
    "</Peers><ParticipantIndex>auto</ParticipantIndex><MaxAutoParticipantIndex>30</MaxAutoParticipantIndex>"
    "</Discovery></Domain></CycloneDDS>"
)  # DDS: domain ids 0..232 map to valid RTPS ports


def ros_topic(namespace: str, *parts: str) -> str:
    """The DDS topic of ROS 2 topic ``/namespace/parts...`` (``rt/`` prefix, no empty parts)."""
    names = [p.strip("/") for p in (namespace, *parts) if p and p.strip("/")]
    if not names:
        raise ValueError("a topic needs a name")
    return "rt/" + "/".join(names)


class DdsLink:
    """A DDS participant on ``domain_id`` with a dispatch thread for its readers.

    ``reader(topic, type, callback)`` subscribes; ``callback(sample, t_mono)`` runs on the
    dispatch thread (keep it short: store and notify). ``writer(topic, type)`` publishes.
    ``close()`` stops the thread and deletes the participant (the remote side sees our
    readers and writers vanish).
    """

    def __init__(self, domain_id: int = 0) -> None:
        if not 0 <= int(domain_id) <= MAX_DOMAIN_ID:
            raise ValueError(f"DDS domain id must be 0..{MAX_DOMAIN_ID}, got {domain_id}")
        self.domain_id = int(domain_id)
        self.participant = DomainParticipant(self.domain_id)
        self._topics: dict[str, Topic] = {}
        self._callbacks: list[tuple[DataReader, Callable[[Any, float], None]]] = []
        self._waitset = WaitSet(self.participant)
        self._wake = GuardCondition(self.participant)
        self._waitset.attach(self._wake)
        self._lock = threading.Lock()
        self._running = True
        self.errors: list[BaseException] = []  # callback failures (kept, not swallowed)
        self._thread = threading.Thread(target=self._loop, name=f"dds-{self.domain_id}", daemon=True)
        self._thread.start()

    def _topic(self, name: str, type_: type) -> Topic:
        topic = self._topics.get(name)
        if topic is None:
            topic = self._topics[name] = Topic(self.participant, name, type_)
        elif topic.data_type is not type_:
            raise ValueError(f"topic {name} already has type {topic.data_type.__name__}")
        return topic

    def writer(self, name: str, type_: type, qos: Qos = WRITER_QOS) -> DataWriter:
        return DataWriter(self.participant, self._topic(name, type_), qos=qos)

    def reader(self, name: str, type_: type, callback: Callable[[Any, float], None],
               qos: Qos = STREAM_READER_QOS) -> DataReader:
        reader = DataReader(self.participant, self._topic(name, type_), qos=qos)
        cond = ReadCondition(reader, SampleState.NotRead | ViewState.Any | InstanceState.Any)
        with self._lock:
            self._callbacks.append((reader, callback))
            self._waitset.attach(cond)
            reader._stitch_condition = cond  # keep it alive with its reader
        self._wake.set(True)
        return reader

    def _loop(self) -> None:
        while self._running:
            self._waitset.wait(duration(milliseconds=50))
            self._wake.set(False)
            with self._lock:
                readers = list(self._callbacks)
            for reader, callback in readers:
                if not self._running:
                    return
                try:
                    samples = reader.take(N=64)
                except Exception as exc:  # noqa: BLE001 - a deleted reader at shutdown
                    if self._running:
                        self.errors.append(exc)
                    continue
                now = time.monotonic()
                for s in samples:
                    if not hasattr(s, "__idl__"):  # an instance disposal, not data
                        continue
                    try:
                        callback(s, now)
                    except Exception as exc:  # noqa: BLE001 - keep dispatching the others
                        self.errors.append(exc)

    def close(self) -> None:
        if not self._running:
            return
        self._running = False
        self._wake.set(True)
        self._thread.join(2.0)
        self._callbacks.clear()
        self._topics.clear()
        self._waitset = None
        participant, self.participant = self.participant, None
        participant.__del__()  # dds_delete: the participant and all it contains, now

    def __enter__(self) -> "DdsLink":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

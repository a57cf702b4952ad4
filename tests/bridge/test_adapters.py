"""Recordings of the shapes real ROS 2 tools write (made here with rosbags): what `BagSource` reads from them."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from veriros_bridge.adapters import BagSource
from veriros_bridge.engine import CertificateView, EvidenceEngine
from veriros_bridge.errors import IncompleteReplay
from veriros_bridge.synth import BagWriter, register_msg, typestore_humble

from tests.bridge.test_events_engine import payload

S = 1_000_000_000


def talker_bag(path: Path, storage: str = "sqlite3", topic: str = "chatter") -> None:
    with BagWriter(path, storage=storage) as w:
        for i in range(10):
            w.write(topic, "std_msgs/msg/String", S + i, {"data": f"Hello World: {i}"})


def retouch_metadata_qos(bag: Path) -> None:
    """metadata.yaml offers a QoS profile the storage file does not hold, as in ROS 2's own talker test bags."""
    meta = bag / "metadata.yaml"
    doc = yaml.safe_load(meta.read_text())
    never = {"sec": 2147483647, "nsec": 4294967295}
    for t in doc["rosbag2_bagfile_information"]["topics_with_message_count"]:
        t["topic_metadata"]["offered_qos_profiles"] = yaml.safe_dump(
            [{"history": 3, "depth": 0, "reliability": 1, "durability": 2, "deadline": never, "lifespan": never,
              "liveliness": 1, "liveliness_lease_duration": never, "avoid_ros_namespace_conventions": False}])
    meta.write_text(yaml.safe_dump(doc))


def test_topics_recorded_without_a_leading_slash_are_bound(tmp_path: Path) -> None:
    talker_bag(tmp_path / "talker")
    with BagSource(tmp_path / "talker") as bag:
        assert bag.topic_counts == {"/chatter": 10}
        got = list(bag.messages({"/chatter"}))
    assert [t for t, _, _ in got] == ["/chatter"] * 10 and got[3][2].data == "Hello World: 3"


def test_a_bag_directory_whose_metadata_disagrees_with_its_storage_fails_instead_of_reading_nothing(
        tmp_path: Path) -> None:
    bag_dir = tmp_path / "talker"
    talker_bag(bag_dir)
    retouch_metadata_qos(bag_dir)
    with BagSource(bag_dir) as bag:
        with pytest.raises(IncompleteReplay, match=r"/chatter: 0 of 10.*try the storage file itself"):
            list(bag.messages({"/chatter"}))
    with BagSource(bag_dir / "talker.db3") as bag:  # the storage file alone has all of them
        assert len(list(bag.messages({"/chatter"}))) == 10


def test_a_trial_on_an_element_of_a_real_bool_array(tmp_path: Path) -> None:
    ts = typestore_humble()
    register_msg(ts, "veriros_test/msg/Flags", "bool[3] bool_values\n")
    with BagWriter(tmp_path / "flags", typestore=ts) as w:
        w.write("/veriros/mission_start", "std_msgs/msg/Empty", S)
        for i in range(4):
            msg = ts.types["veriros_test/msg/Flags"](bool_values=np.array([i != 2, True, False]))
            w.write("/flags", "veriros_test/msg/Flags", 2 * S + i, msg)
    cert = CertificateView.from_payload(payload(probabilistic=[{"id": "perception"}],
                                                event_map={"/flags:bool_values[0]": "trial"}))
    engine = EvidenceEngine(cert, config_sha256=None)
    out: list[Any] = []
    with BagSource(tmp_path / "flags") as bag:
        for topic, t, msg in bag.messages(engine.topics):
            out += engine.on_message(topic, t, msg)
    assert ['"failures":1' in ev.rest for ev in out] == [False, False, True, False]

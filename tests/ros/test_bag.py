"""MCAP bags: tolerant reader, writer, player and recorder nodes over real DDS on loopback."""

from __future__ import annotations

import argparse
import os
import re
import shutil
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message, serialize_message
from rosbags.rosbag2 import Reader
from sensor_msgs.msg import Image
from std_msgs.msg import String

from geocond_ros.bag import BagReader, BagWriter, read_messages, write_bag, BagError
from geocond_ros.conversions import array_to_image
from geocond_ros.typestore import project_typestore

PY = sys.executable
T0 = 1_700_000_000_000_000_000
IMG, TXT = "/cam/image", "/cam/text"


def _image(k: int) -> bytes:
    rng = np.random.default_rng(k)
    return serialize_message(array_to_image(rng.integers(0, 256, (200, 300, 3), dtype=np.uint8), "rgb8"))


def _text(k: int) -> bytes:
    return serialize_message(String(data=f"message {k}"))


def _messages(n: int, dt_ns: int = 50_000_000) -> list[tuple[str, str, int, bytes]]:
    out = []
    for k in range(n):
        out.append((IMG, "sensor_msgs/msg/Image", T0 + k * dt_ns, _image(k)))
        out.append((TXT, "std_msgs/msg/String", T0 + k * dt_ns + 1000, _text(k)))
    return out


@pytest.fixture(scope="module")
def big_bag(tmp_path_factory) -> tuple[Path, list]:
    """20 images (180 kB each: several 1 MiB chunks) + 20 strings, 50 ms apart."""
    msgs = _messages(20)
    path = tmp_path_factory.mktemp("bags") / "big"
    write_bag(path, msgs)
    return path, msgs


@pytest.fixture(scope="module")
def text_bag(tmp_path_factory) -> tuple[Path, list]:
    """21 strings 100 ms apart (2.0 s of bag)."""
    msgs = [(TXT, "std_msgs/msg/String", T0 + k * 100_000_000, _text(k)) for k in range(21)]
    path = tmp_path_factory.mktemp("bags") / "text"
    write_bag(path, msgs)
    return path, msgs


def _chunk_offsets(mcap: Path) -> list[int]:
    data = mcap.read_bytes()
    pos, out = 8, []
    while pos < len(data):
        op, n = data[pos], struct.unpack_from("<Q", data, pos + 1)[0]
        if op == 0x06:
            out.append(pos)
        if op == 0x0F:
            break
        pos += 9 + n
    return out


# --------------------------------------------------------------------------- reader (no ROS graph)
def test_reader_matches_rosbags_on_intact_bag(big_bag):
    path, msgs = big_bag
    reader = BagReader(path)
    got = list(reader.messages())
    assert reader.issues == []
    with Reader(path) as ref:
        expected = [(c.topic, t, bytes(d)) for c, t, d in ref.messages()]
    assert [(m.topic, m.log_time_ns, m.data) for m in got] == expected
    assert expected == [(t, ts, d) for t, _, ts, d in msgs]
    assert [m.index for m in got] == list(range(len(msgs)))
    assert {k: (v.msgtype, v.message_count) for k, v in reader.topics.items()} == {
        IMG: ("sensor_msgs/msg/Image", 20), TXT: ("std_msgs/msg/String", 20)}
    assert reader.message_count == 40 and reader.start_time_ns == T0
    assert len(_chunk_offsets(next(path.glob("*.mcap")))) >= 3
    # topic filter and start time
    only = list(reader.messages([TXT], start_ns=T0 + 500_000_000))
    assert [m.data for m in only] == [_text(k) for k in range(10, 20)]


@pytest.mark.parametrize("compress", [False, True])
def test_reader_recovers_every_complete_message_of_a_truncated_bag(tmp_path, compress):
    msgs = _messages(12)
    src = write_bag(tmp_path / "src", msgs, compress=compress)
    data = next(src.glob("*.mcap")).read_bytes()
    chunks = _chunk_offsets(next(src.glob("*.mcap")))
    cut = chunks[1] + (chunks[2] - chunks[1]) // 2  # the middle of the second chunk
    bag = tmp_path / "cut"
    shutil.copytree(src, bag)
    next(bag.glob("*.mcap")).write_bytes(data[:cut])
    reader = BagReader(bag)
    got = list(reader.messages())
    n = len(got)
    # a prefix of the bag, including messages of the cut-off chunk
    assert [(m.topic, m.data) for m in got] == [(t, d) for t, _, _, d in msgs[:n]]
    first_chunk = sum(1 for m in got if m.offset < chunks[1]) if not compress else None
    assert n > (first_chunk or 0) and n < len(msgs)
    kinds = [i.kind for i in reader.issues]
    assert kinds[0] == "truncated" and "missing" in kinds
    assert reader.issues[0].offset == chunks[1] and reader.issues[0].message_index == n
    assert f"first affected message index {n}" in str(reader.issues[0])
    with pytest.raises(BagError, match="truncated"):
        read_messages(bag)


def test_reader_skips_a_corrupt_record_and_resumes_at_the_next_chunk(big_bag, tmp_path):
    path, msgs = big_bag
    mcap = next(path.glob("*.mcap"))
    intact = list(BagReader(path).messages())
    chunks = _chunk_offsets(mcap)
    victim = next(m for m in intact if chunks[1] < m.offset < chunks[2] and m.index > intact[0].index + 1
                  and any(x.offset == m.offset for x in intact))
    bag = tmp_path / "corrupt"
    shutil.copytree(path, bag)
    data = bytearray(mcap.read_bytes())
    data[victim.offset] = 0x77  # opcode of a message record inside the second chunk
    next(bag.glob("*.mcap")).write_bytes(bytes(data))
    reader = BagReader(bag)
    got = list(reader.messages())
    in_chunk2 = [m.index for m in intact if chunks[1] < m.offset < chunks[2]]
    lost = [i for i in in_chunk2 if i >= victim.index]
    assert [m.data for m in got] == [m.data for m in intact if m.index not in lost]
    assert [m.index for m in got] == list(range(len(got)))  # positions among the intact messages
    first = reader.issues[0]
    assert first.kind == "corrupt" and first.offset == victim.offset and first.message_index == victim.index
    assert "invalid record opcode 0x77" in first.detail
    # a damaged chunk header: resynchronised on the next chunk through the summary's chunk index
    data = bytearray(mcap.read_bytes())
    data[chunks[2]] = 0x55
    next(bag.glob("*.mcap")).write_bytes(bytes(data))
    reader = BagReader(bag)
    got = list(reader.messages())
    in_chunk3 = {m.index for m in intact if chunks[2] < m.offset < chunks[3]}
    assert [m.data for m in got] == [m.data for m in intact if m.index not in in_chunk3]
    assert f"resuming at the chunk at byte {chunks[3]}" in str(reader.issues[0])


def test_writer_flush_survives_a_killed_writer(tmp_path):
    """Flushed chunks are on disk before close; the tolerant reader replays a never-closed bag."""
    w = BagWriter(tmp_path / "b")
    w.add_topic(TXT, "std_msgs/msg/String")
    for k in range(5):
        w.write(TXT, T0 + k, _text(k))
    assert w.flush()
    w.write(TXT, T0 + 9, _text(9))  # pending, lost with the process
    data = next((tmp_path / "b").glob("*.mcap")).read_bytes()  # what a SIGKILL would leave
    bag = tmp_path / "killed"
    bag.mkdir()
    (bag / "killed.mcap").write_bytes(data)
    w.close()
    reader = BagReader(bag)
    assert [m.data for m in reader.messages()] == [_text(k) for k in range(5)]
    assert [i.kind for i in reader.issues] == ["truncated"] and "never closed" in reader.issues[0].detail
    assert len(read_messages(tmp_path / "b")) == 6
    with pytest.raises(BagError, match="exists"):
        BagWriter(tmp_path / "b")
    with pytest.raises(BagError, match="unknown to the typestore"):
        BagWriter(tmp_path / "c").add_topic("/x", "nope_msgs/msg/Nope")


# --------------------------------------------------------------------------- player over DDS
def _same_cdr(received: list[bytes], sent: list[bytes]) -> bool:
    """Byte-identical up to the transport's trailing alignment: Fast DDS pads a serialized payload
    to a multiple of 4 bytes (``message 0`` as String: 17 bytes sent, 20 received)."""
    return len(received) == len(sent) and all(
        r[: len(s)] == s and len(r) == len(s) + (-len(s)) % 4 for r, s in zip(received, sent))


class _Sink:
    """Raw subscriptions in the test process; records (topic, bytes, receive time)."""

    def __init__(self, ctx, topics):
        self.node = rclpy.create_node("test_sink", context=ctx)
        self.got: dict[str, list[tuple[bytes, float]]] = {t: [] for t in topics}
        qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        for t, cls in topics.items():
            self.node.create_subscription(cls, t, lambda b, _t=t: self.got[_t].append((b, time.monotonic())),
                                          qos, raw=True)
        self.ex = SingleThreadedExecutor(context=ctx)
        self.ex.add_node(self.node)

    def run(self, argv, timeout=40.0):
        proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + timeout
        while proc.poll() is None and time.monotonic() < deadline:
            self.ex.spin_once(timeout_sec=0.005)
        end = time.monotonic() + 0.5  # anything still in flight
        while time.monotonic() < end:
            self.ex.spin_once(timeout_sec=0.01)
        if proc.poll() is None:
            proc.kill()
        out, err = proc.communicate(timeout=10)
        return proc.returncode, out, err

    def data(self, topic):
        return [b for b, _ in self.got[topic]]

    def close(self):
        self.ex.shutdown()
        self.node.destroy_node()


def _player(bag, *extra):
    return [PY, "-m", "geocond_ros.nodes.bag_player", "--bag", str(bag), "--wait-for-subscribers", "1",
            "--wait-timeout", "20", *extra]


def test_player_replays_every_message_byte_identical_in_order(rclpy_context, big_bag):
    path, msgs = big_bag
    sink = _Sink(rclpy_context, {IMG: Image, TXT: String})
    try:
        rc, out, err = sink.run(_player(path, "--rate", "0"))
    finally:
        sink.close()
    assert rc == 0, err
    assert _same_cdr(sink.data(IMG), [d for t, _, _, d in msgs if t == IMG])
    assert _same_cdr(sink.data(TXT), [d for t, _, _, d in msgs if t == TXT])
    assert "published 40 messages on 2 topics" in out


def test_player_rate_offset_and_remap(rclpy_context, text_bag):
    path, msgs = text_bag
    live = "/live/text"
    sink = _Sink(rclpy_context, {live: String, TXT: String})
    try:
        rc, out, err = sink.run(_player(path, "--rate", "2", "--start-offset", "1.0", "--remap", f"{TXT}:={live}",
                                        "--wait-topics", live))
    finally:
        sink.close()
    assert rc == 0, err
    assert _same_cdr(sink.data(live), [_text(k) for k in range(10, 21)])  # t >= first + 1.0 s
    assert sink.data(TXT) == []  # remapped away
    times = [t for _, t in sink.got[live]]
    span = times[-1] - times[0]
    assert 0.45 <= span <= 1.5, span  # 1.0 s of bag at rate 2 = 0.5 s (never faster)


def test_player_as_fast_as_possible_and_loop(rclpy_context, text_bag):
    path, msgs = text_bag
    sink = _Sink(rclpy_context, {TXT: String})
    try:
        rc, out, err = sink.run(_player(path, "--rate", "0", "--loop", "--loop-count", "3"))
    finally:
        sink.close()
    assert rc == 0, err
    assert _same_cdr(sink.data(TXT), [d for *_, d in msgs] * 3)
    times = [t for _, t in sink.got[TXT]]
    assert times[-1] - times[0] < 1.5  # 3 x 2 s of bag in well under real time
    assert "3 passes" in out


def test_player_replays_intact_messages_of_damaged_bags(rclpy_context, big_bag, tmp_path):
    path, msgs = big_bag
    mcap = next(path.glob("*.mcap"))
    data = mcap.read_bytes()
    chunks = _chunk_offsets(mcap)
    cut = tmp_path / "cut.mcap"  # a bare .mcap file, cut in the middle of the third chunk
    cut.write_bytes(data[: chunks[2] + (chunks[3] - chunks[2]) // 2])
    n_intact = len(list(BagReader(cut).messages()))
    assert 0 < n_intact < len(msgs)
    sink = _Sink(rclpy_context, {IMG: Image, TXT: String})
    try:
        rc, out, err = sink.run(_player(cut, "--rate", "0"))
    finally:
        sink.close()
    assert rc == 1, err
    prefix = msgs[:n_intact]
    assert _same_cdr(sink.data(IMG), [d for t, _, _, d in prefix if t == IMG])
    assert _same_cdr(sink.data(TXT), [d for t, _, _, d in prefix if t == TXT])
    assert re.search(rf"DAMAGED BAG: truncated bag .*cut\.mcap at byte offset {chunks[2]}, first affected "
                     rf"message index {n_intact}", err), err
    assert f"published {n_intact} messages" in out


def test_player_replays_every_intact_message_of_a_bag_with_a_corrupt_record(rclpy_context, tmp_path):
    pad = "x" * 60_000  # ~60 kB strings: several chunks
    msgs = [(TXT, "std_msgs/msg/String", T0 + k * 1_000_000, serialize_message(String(data=f"{k} {pad}")))
            for k in range(60)]
    src = write_bag(tmp_path / "src", msgs)
    mcap = next(src.glob("*.mcap"))
    intact = list(BagReader(src).messages())
    victim = intact[25]  # a message record in the middle of the bag
    data = bytearray(mcap.read_bytes())
    data[victim.offset] = 0x77  # invalid opcode
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    reader = BagReader(bad)
    survivors = [m.data for m in reader.messages()]
    assert 0 < len(survivors) < len(msgs) and reader.issues and reader.issues[0].kind == "corrupt"
    sink = _Sink(rclpy_context, {TXT: String})
    try:
        rc, out, err = sink.run(_player(bad, "--rate", "0"))
    finally:
        sink.close()
    got = sink.data(TXT)
    assert rc == 1, err
    assert len(got) == len(survivors) and all(g[: len(s)] == s for g, s in zip(got, survivors))
    assert re.search(rf"DAMAGED BAG: .*bad\.mcap at byte offset {victim.offset}, first affected message index 25", err), err
    assert "invalid record opcode 0x77" in err
    assert f"published {len(survivors)} messages" in out


def test_player_rejects_bad_arguments(ros_domain, text_bag, tmp_path):
    path, _ = text_bag
    env = dict(os.environ)
    r = subprocess.run(_player(path, "--topics", "/not/there"), capture_output=True, text=True, env=env, timeout=30)
    assert r.returncode == 2 and "not in the bag" in r.stderr
    r = subprocess.run(_player(tmp_path / "nothing"), capture_output=True, text=True, env=env, timeout=30)
    assert r.returncode == 2 and "no such file" in r.stderr
    r = subprocess.run(_player(path, "--wait-timeout", "0.5"), capture_output=True, text=True, env=env, timeout=30)
    assert r.returncode == 2 and f"fewer than 1 subscribers on ['{TXT}'] after 0.5 s" in r.stderr
    r = subprocess.run(_player(path, "--wait-topics", "/x"), capture_output=True, text=True, env=env, timeout=30)
    assert r.returncode == 2 and "wait_topics: ['/x'] are not replayed topics" in r.stderr


# --------------------------------------------------------------------------- recorder over DDS
def test_recorder_sigterm_closes_a_bag_readable_by_rosbags_and_mcap(rclpy_context, tmp_path):
    out = tmp_path / "rec"
    img_topic, txt_topic = "/rec/image", "/rec/text"
    node = rclpy.create_node("test_publisher", context=rclpy_context)
    qos = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
    pub_img = node.create_publisher(Image, img_topic, qos)
    pub_txt = node.create_publisher(String, txt_topic, qos)
    wire: dict[str, list[bytes]] = {img_topic: [], txt_topic: []}  # what a raw reader gets
    for topic, cls in ((img_topic, Image), (txt_topic, String)):
        node.create_subscription(cls, topic, lambda b, _t=topic: wire[_t].append(b), qos, raw=True)
    ex = SingleThreadedExecutor(context=rclpy_context)
    ex.add_node(node)
    proc = subprocess.Popen([PY, "-m", "geocond_ros.nodes.recorder", "--output", str(out),
                             "--topic", img_topic, "--topic", f"{txt_topic}:std_msgs/msg/String",
                             "--ros-args", "-p", "flush_period:=0.2"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    n = 15
    try:
        deadline = time.monotonic() + 30
        while (pub_img.get_subscription_count() < 2 or pub_txt.get_subscription_count() < 2) \
                and time.monotonic() < deadline and proc.poll() is None:
            ex.spin_once(timeout_sec=0.05)
        assert pub_img.get_subscription_count() == 2 and pub_txt.get_subscription_count() == 2
        time.sleep(0.3)
        for k in range(n):
            pub_img.publish(deserialize_message(_image(k), Image))
            pub_txt.publish(String(data=f"message {k}"))
        # acknowledged = held by the recorder's DDS readers: nothing of it may be lost now
        assert pub_img.wait_for_all_acked(rclpy.duration.Duration(seconds=20))
        assert pub_txt.wait_for_all_acked(rclpy.duration.Duration(seconds=20))
        while min(len(v) for v in wire.values()) < n and time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.05)
        proc.send_signal(signal.SIGTERM)
        stdout, stderr = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
        ex.shutdown()
        node.destroy_node()
    assert proc.returncode == 0, stderr
    assert f"wrote {2 * n} messages on 2 topics" in stdout
    # rosbags: the recorded bytes are the wire bytes (alignment padding aside: this in-process
    # reader gets the unpadded payload, the recorder in its own process the padded one)
    with Reader(out) as reader:
        assert reader.message_count == 2 * n
        got: dict[str, list[bytes]] = {img_topic: [], txt_topic: []}
        for conn, _t, raw in reader.messages():
            got[conn.topic].append(bytes(raw))
        types = {c.topic: c.msgtype for c in reader.connections}
    assert types == {img_topic: "sensor_msgs/msg/Image", txt_topic: "std_msgs/msg/String"}
    assert _same_cdr(got[img_topic], wire[img_topic]) and _same_cdr(got[txt_topic], wire[txt_topic])
    assert [deserialize_message(b, Image) for b in got[img_topic]] == [deserialize_message(_image(k), Image)
                                                                       for k in range(n)]
    ts = project_typestore()
    assert [ts.deserialize_cdr(b, "std_msgs/msg/String").data for b in got[txt_topic]] == [
        f"message {k}" for k in range(n)]
    # the mcap library with the schemas embedded in the file
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with open(next(out.glob("*.mcap")), "rb") as f:
        decoded = [(ch.topic, msg) for _s, ch, _m, msg in
                   make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages()]
    assert [m.data for t, m in decoded if t == txt_topic] == [f"message {k}" for k in range(n)]
    imgs = [m for t, m in decoded if t == img_topic]
    assert len(imgs) == n and (imgs[4].width, imgs[4].height, imgs[4].encoding) == (300, 200, "rgb8")
    assert bytes(imgs[4].data) == bytes(deserialize_message(_image(4), Image).data)


# --------------------------------------------------------------------------- geocond play / record
def test_cli_registers_play_and_record(ros_domain, text_bag, tmp_path):
    from geocond_ros import cli
    from geocond_ros.nodes import bag_player, recorder

    parser = argparse.ArgumentParser(prog="geocond")
    cli.register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["play", str(text_bag[0]), "--rate", "0", "--loop", "--loop-count", "2",
                              "--remap", "/a:=/b", "--ros-args", "-p", "qos_depth:=7"])
    assert args.func is bag_player.run
    assert (args.bag, args.rate, args.loop, args.loop_count, args.remap, args.ros_args) == (
        str(text_bag[0]), 0.0, True, 2, ["/a:=/b"], ["-p", "qos_depth:=7"])
    rec = parser.parse_args(["record", str(tmp_path / "o"), "--topic", "/x", "/y:std_msgs/msg/String"])
    assert rec.func is recorder.run and rec.output == str(tmp_path / "o")
    assert rec.topics == ["/x", "/y:std_msgs/msg/String"]
    # run in-process: no subscribers needed at rate 0; a remap of an unknown topic is refused
    ok = parser.parse_args(["play", str(text_bag[0]), "--rate", "0"])
    assert ok.func(ok) == 0
    bad = parser.parse_args(["play", str(text_bag[0]), "--remap", "/nope:=/b"])
    assert bad.func(bad) == 2


def test_params_file_and_precedence(ros_domain, text_bag, tmp_path, capsys):
    """``--ros-args --params-file`` sets parameters; an explicit flag beats the file."""
    from geocond_ros.nodes import bag_player

    cfg = tmp_path / "player.yaml"
    cfg.write_text("bag_player:\n  ros__parameters:\n    topics: ['/from/file']\n    rate: 0.0\n")
    assert bag_player.main(["--bag", str(text_bag[0]), "--ros-args", "--params-file", str(cfg)]) == 2
    assert "topics ['/from/file'] are not in the bag" in capsys.readouterr().err
    assert bag_player.main(["--bag", str(text_bag[0]), "--topics", TXT, "--ros-args", "--params-file", str(cfg)]) == 0
    assert "published 21 messages on 1 topics" in capsys.readouterr().out


def test_recorder_all_topics_adapts_to_best_effort_publishers(rclpy_context, tmp_path):
    """``--all`` finds topics and types in the graph; a best-effort publisher is matched (best-effort
    subscription); SIGINT closes the bag once /diagnostics shows every message received."""
    from diagnostic_msgs.msg import DiagnosticArray
    from geocond_ros.qos import camera_input_qos

    out = tmp_path / "all"
    node = rclpy.create_node("test_be_publisher", context=rclpy_context)
    pub = node.create_publisher(String, "/be/text", camera_input_qos(depth=20))
    received = {"n": -1}

    def on_diag(msg):
        for st in msg.status:
            if st.name == "/recorder":
                received["n"] = int({kv.key: kv.value for kv in st.values}["received"])

    node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, 10)
    ex = SingleThreadedExecutor(context=rclpy_context)
    ex.add_node(node)
    proc = subprocess.Popen([PY, "-m", "geocond_ros.nodes.recorder", "-o", str(out), "--all",
                             "--ros-args", "-p", "diagnostics_period:=0.1",
                             "-p", "exclude:=[/diagnostics,/rosout,/parameter_events]"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 30
        while pub.get_subscription_count() < 1 and time.monotonic() < deadline and proc.poll() is None:
            ex.spin_once(timeout_sec=0.05)
        assert pub.get_subscription_count() == 1
        time.sleep(0.3)
        for k in range(10):
            pub.publish(String(data=f"be {k}"))
            time.sleep(0.01)
        while received["n"] < 10 and time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.05)
        assert received["n"] == 10
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
        ex.shutdown()
        node.destroy_node()
    assert proc.returncode == 0, stderr
    assert "recording /be/text [std_msgs/msg/String]" in stdout
    with Reader(out) as reader:
        conns = {c.topic: c for c in reader.connections}
        assert set(conns) == {"/be/text"}
        qos = conns["/be/text"].ext.offered_qos_profiles
        assert qos and qos[0].reliability.name == "BEST_EFFORT"
        texts = [project_typestore().deserialize_cdr(bytes(d), "std_msgs/msg/String").data
                 for _c, _t, d in reader.messages()]
    assert texts == [f"be {k}" for k in range(10)]

"""scv-zenoh against real parts: a real Zenoh router and peer (eclipse-zenoh), ROS 2 messages
decoded by an independent CDR implementation holding the ROS 2 Jazzy message definitions
(rosbags' typestore), type hashes checked against rosbags' RIHS01, every field compared with the
daemon's own answer read over iceoryx2.

It starts, in a work directory: a Zenoh router (tests/zenoh/zenoh_router.py), `scvd serve` with a
calibration for stream "rig", a synthetic camera (`scv stream`), and `scv-zenoh publish`
connected to the router; this process joins as a Zenoh *client* of the router (so everything it
receives went through the router) and as a local iceoryx2 subscriber of the daemon. Then:

- the liveliness tokens of the node and its five publishers, parsed field by field;
- stereo_msgs/DisparityImage, sensor_msgs/Image (32FC1 depth and the rgb8 rectified left image),
  sensor_msgs/PointCloud2 and sensor_msgs/CameraInfo decoded by rosbags, each field against the daemon's answer of the same
  capture time; the rmw_zenoh attachment (sequence number, source timestamp, GID);
- the plain keys scv/rig/disparity (16-bit, 1/256 px) and scv/rig/depth_mm against the daemon's;
- the other direction (`scv-zenoh feed`): this process publishes a rectified stereo pair and its
  camera infos as ROS 2 CDR in rmw_zenoh's format (rosbags' serializer, Zenoh's attachment
  serializer); the disparity comes back with the exact stamps and frame_id, f and T of the camera
  infos, and the texture's known shift; a truncated image, a 16UC1 image, a malformed attachment
  and a left and right of different sizes are refused and counted, and feeding goes on;
- faults: the router killed and restarted (the bridge reconnects), the remote subscriber gone
  and a new one come, the daemon restarted under the running bridge, the bridge killed (the
  daemon serves on).

Usage: ros2_check.py --bin-dir DIR --work DIR. Prints one JSON summary line; exits 1 on failure.
"""

import argparse
import ctypes
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time

import iceoryx2 as iox2
import numpy as np
import zenoh
from rosbags.typesys import Stores, get_typestore

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
sys.path.insert(0, os.path.join(ROOT, "client", "python"))
import scv_protocol as scv  # noqa: E402

STREAM = "rig"
WIDTH, HEIGHT = 320, 240
FOCAL_PX, BASELINE_M = 300.0, 0.12
TYPES = {
    "disparity": ("/rig/disparity", "stereo_msgs/msg/DisparityImage"),
    "depth": ("/rig/depth/image_rect", "sensor_msgs/msg/Image"),
    "points": ("/rig/points2", "sensor_msgs/msg/PointCloud2"),
    "camera_info": ("/rig/left/camera_info", "sensor_msgs/msg/CameraInfo"),
    "left_image": ("/rig/left/image_rect_color", "sensor_msgs/msg/Image"),
}
FRAME_ID = "rig_left_optical_frame"


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def write_calibration(work):
    """A rectified pinhole pair (identity R, no distortion) as ROS camera_info files."""
    cx, cy = WIDTH / 2 - 0.5, HEIGHT / 2 - 0.5

    def write(name, tx):
        k = [FOCAL_PX, 0, cx, 0, FOCAL_PX, cy, 0, 0, 1]
        p = [FOCAL_PX, 0, cx, tx, 0, FOCAL_PX, cy, 0, 0, 0, 1, 0]
        path = os.path.join(work, f"{name}.yaml")
        with open(path, "w") as f:
            f.write(f"image_width: {WIDTH}\nimage_height: {HEIGHT}\ncamera_name: {name}\n")
            f.write(f"camera_matrix:\n  rows: 3\n  cols: 3\n  data: {k}\n")
            f.write("distortion_model: plumb_bob\n")
            f.write("distortion_coefficients:\n  rows: 1\n  cols: 5\n  data: [0, 0, 0, 0, 0]\n")
            f.write("rectification_matrix:\n  rows: 3\n  cols: 3\n  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]\n")
            f.write(f"projection_matrix:\n  rows: 3\n  cols: 4\n  data: {p}\n")
        return path

    return write("left", 0.0), write("right", -FOCAL_PX * BASELINE_M)


class Procs:
    """The child processes, each logging to a file of the work directory."""

    def __init__(self, work, env):
        self.work, self.env, self.procs = work, env, {}

    def start(self, name, argv):
        log = open(os.path.join(self.work, f"{name}.log"), "a")
        self.procs[name] = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, env=self.env,
                                            stdin=subprocess.DEVNULL)
        return self.procs[name]

    def wait_log(self, name, text, timeout_s):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if text in self.log(name):
                return True
            if self.procs[name].poll() is not None:
                return False
            time.sleep(0.05)
        return False

    def log(self, name):
        try:
            with open(os.path.join(self.work, f"{name}.log")) as f:
                return f.read()
        except OSError:
            return ""

    def stop(self, name, sig=signal.SIGTERM, timeout_s=10):
        p = self.procs.get(name)
        if p is None or p.poll() is not None:
            return p.returncode if p else None
        p.send_signal(sig)
        try:
            return p.wait(timeout_s)
        except subprocess.TimeoutExpired:
            p.kill()
            return p.wait()

    def stop_all(self):
        for name in list(self.procs):
            self.stop(name)


class Local:
    """The daemon's answers over iceoryx2: disparity, depth and points by capture time."""

    def __init__(self, domain):
        self.node = scv.create_node("py-zenoh-check", domain)
        self.subs = {}
        self.open()
        self.answers = {"disparity": {}, "depth": {}, "points": {}, "rectified_left": {}}

    def open(self):
        self.subs = {}
        for output, element in (("disparity", ctypes.c_float), ("depth", ctypes.c_float),
                                ("points", ctypes.c_float), ("rectified_left", ctypes.c_uint8)):
            name = iox2.ServiceName.new(f"scv/{STREAM}/{output}")
            service = scv.open_with_retry(
                lambda: self.node.service_builder(name).publish_subscribe(iox2.Slice[element])
                .user_header(scv.DisparityHeader).open(), 30.0)
            self.subs[output] = (service, service.subscriber_builder().create(), element)

    def poll(self):
        got = 0
        for output, (_, sub, element) in self.subs.items():
            while True:
                sample = sub.receive()
                if sample is None:
                    break
                h = sample.user_header().contents
                data = np.ctypeslib.as_array(scv.payload_array(sample, element)).copy()
                fields = {k: getattr(h, k) for k in (
                    "sequence", "capture_time_nanos", "width", "height", "fx_px", "fy_px", "cx_px", "cy_px",
                    "right_cx_px", "baseline", "min_disparity_px", "max_disparity_px", "delta_disparity_px",
                    "valid_x", "valid_y", "valid_width", "valid_height", "status")}
                sample.delete()
                if fields["status"] != 0:
                    continue
                book = self.answers[output]
                book[fields["capture_time_nanos"]] = (fields, data)
                for old in sorted(book)[:-60]:
                    del book[old]
                got += 1
        return got

    def by_stamp(self, output, stamp_nanos):
        """The answer whose capture time maps to this system-clock stamp (within 3 ms)."""
        offset = time.time_ns() - time.monotonic_ns()
        best = None
        for capture, entry in self.answers[output].items():
            err = abs(capture + offset - stamp_nanos)
            if err < 3_000_000 and (best is None or err < best[0]):
                best = (err, entry)
        return best[1] if best else None

    def by_sequence(self, output, sequence):
        for fields, data in self.answers[output].values():
            if fields["sequence"] == sequence:
                return fields, data
        return None


def parse_attachment(raw):
    """rmw_zenoh's attachment with Zenoh's own deserializer: i64, i64, a 16-byte list (33 bytes)."""
    seq, ts, gid = zenoh.ext.z_deserialize(tuple[zenoh.ext.Int64, zenoh.ext.Int64, list[zenoh.ext.UInt8]],
                                           zenoh.ZBytes(raw))
    if len(raw) != 8 + 8 + 1 + len(gid):
        raise ValueError(f"the attachment has {len(raw)} bytes, not 8 + 8 + 1 + {len(gid)}")
    return seq, ts, bytes(gid)


def decode_compact(raw):
    head = np.frombuffer(raw[:64], np.uint8)
    magic = bytes(head[:4])
    version, encoding = np.frombuffer(raw[4:8], "<u2")
    width, height = np.frombuffer(raw[8:16], "<u4")
    sequence, = np.frombuffer(raw[16:24], "<u8")
    stamp, = np.frombuffer(raw[24:32], "<i8")
    floats = np.frombuffer(raw[32:60], "<f4")
    dtype = "<u2" if encoding == 1 else "<f4"
    values = np.frombuffer(raw[64:], dtype).reshape(int(height), int(width))
    return dict(magic=magic, version=int(version), encoding=int(encoding), width=int(width), height=int(height),
                sequence=int(sequence), stamp=int(stamp), counts=float(floats[0]), fx=float(floats[1]),
                baseline=float(floats[2]), cx=float(floats[3]), right_cx=float(floats[4]),
                min_disparity=float(floats[5]), max_disparity=float(floats[6])), values


def nan_equal(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return a.shape == b.shape and bool(np.all((a == b) | (np.isnan(a) & np.isnan(b))))


class Remote:
    """This process's Zenoh client session and what it received."""

    def __init__(self, endpoint):
        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        self.session = zenoh.open(conf)
        self.store = get_typestore(Stores.ROS2_JAZZY)
        self.hashes = {k: self.store.hash_rihs01(t) for k, (_, t) in TYPES.items()}
        self.received = {k: [] for k in (*TYPES, "plain_disparity", "plain_depth_mm")}
        self.subs = []
        for kind, (topic, typename) in TYPES.items():
            pkg, _, name = typename.split("/")
            key = f"0/{topic.strip('/')}/{pkg}::msg::dds_::{name}_/*"
            self.subs.append(self.session.declare_subscriber(key, self.handler(kind)))
        self.subs.append(self.session.declare_subscriber(f"scv/{STREAM}/disparity", self.handler("plain_disparity")))
        self.subs.append(self.session.declare_subscriber(f"scv/{STREAM}/depth_mm", self.handler("plain_depth_mm")))

    def handler(self, kind):
        def on_sample(sample):
            att = sample.attachment.to_bytes() if sample.attachment is not None else None
            self.received[kind].append((str(sample.key_expr), sample.payload.to_bytes(), att, time.time_ns()))
            del self.received[kind][:-40]
        return on_sample

    def count(self):
        return sum(len(v) for v in self.received.values())

    def tokens(self):
        return [str(r.ok.key_expr) for r in self.session.liveliness().get("@ros2_lv/0/**", timeout=5.0) if r.ok]


def check_tokens(tokens, remote, failures, checks):
    nodes = [t for t in tokens if "/NN/" in t]
    pubs = [t for t in tokens if "/MP/" in t]
    checks["liveliness tokens"] = len(tokens)
    node_ok = any(t.split("/")[5:] == ["NN", "%", "%", "scv_stereo"] and t.split("/")[3] == t.split("/")[4] == "0"
                  for t in nodes)
    if not node_ok:
        failures.append(f"no node token @ros2_lv/0/<zid>/0/0/NN/%/%/scv_stereo among {tokens}")
    for kind, (topic, typename) in TYPES.items():
        pkg, _, name = typename.split("/")
        want = [topic.replace("/", "%"), f"{pkg}::msg::dds_::{name}_", remote.hashes[kind], "::,10:,:,:,,"]
        match = [t for t in pubs if t.split("/")[9:] == want and t.split("/")[6:9] == ["%", "%", "scv_stereo"]]
        if not match:
            failures.append(f"no publisher token for {topic} ({want}) among {pubs}")
    checks["publisher tokens"] = len(pubs)


def check_ros(remote, local, failures, checks):
    """Every ROS message received against the daemon's answer of the same capture time."""
    store = remote.store
    seen = {k: 0 for k in TYPES}
    gids = {}
    for kind, (topic, typename) in TYPES.items():
        pkg, _, name = typename.split("/")
        last_seq = None
        for key, payload, att, arrival in remote.received[kind]:
            want_key = f"0/{topic.strip('/')}/{pkg}::msg::dds_::{name}_/{remote.hashes[kind]}"
            if key != want_key:
                failures.append(f"{kind}: key {key}, want {want_key}")
                continue
            if att is None:
                failures.append(f"{kind}: a message without the rmw_zenoh attachment")
                continue
            seq, ts, gid = parse_attachment(att)
            if len(gid) != 16 or (last_seq is not None and seq <= last_seq) or abs(arrival - ts) > 2e9:
                failures.append(f"{kind}: attachment seq {seq} after {last_seq}, ts {ts} vs now {arrival}, gid {gid}")
            last_seq = seq
            gids.setdefault(kind, set()).add(gid)
            msg = store.deserialize_cdr(payload, typename)
            stamp = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
            if msg.header.frame_id != FRAME_ID:
                failures.append(f"{kind}: frame_id {msg.header.frame_id!r}")
            source = {"points": "points", "depth": "depth", "left_image": "rectified_left"}.get(kind, "disparity")
            entry = local.by_stamp(source, stamp)
            if entry is None:
                continue
            h, data = entry
            w, ht = h["width"], h["height"]
            if kind == "disparity":
                img = msg.image
                ok = (img.encoding == "32FC1" and img.width == w and img.height == ht and img.step == 4 * w
                      and img.is_bigendian == 0 and img.header.frame_id == FRAME_ID
                      and np.array_equal(np.frombuffer(img.data.tobytes(), "<f4"), data[: w * ht])
                      and np.float32(msg.f) == np.float32(h["fx_px"]) and np.float32(msg.t) == np.float32(h["baseline"])
                      and (msg.valid_window.x_offset, msg.valid_window.y_offset, msg.valid_window.width,
                           msg.valid_window.height) == (h["valid_x"], h["valid_y"], h["valid_width"], h["valid_height"])
                      and np.float32(msg.min_disparity) == np.float32(h["min_disparity_px"])
                      and np.float32(msg.max_disparity) == np.float32(h["max_disparity_px"])
                      and np.float32(msg.delta_d) == np.float32(h["delta_disparity_px"]))
            elif kind == "depth":
                ok = (msg.encoding == "32FC1" and msg.width == w and msg.height == ht and msg.step == 4 * w
                      and nan_equal(np.frombuffer(msg.data.tobytes(), "<f4"), data[: w * ht]))
            elif kind == "points":
                fields = [(f.name, f.offset, f.datatype, f.count) for f in msg.fields]
                ok = (fields == [("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1), ("rgb", 12, 7, 1)]
                      and msg.width == w and msg.height == ht and msg.point_step == 16 and msg.row_step == 16 * w
                      and not msg.is_bigendian and not msg.is_dense
                      and nan_equal(np.frombuffer(msg.data.tobytes(), "<f4"), data[: 4 * w * ht]))
            elif kind == "left_image":
                ok = (msg.encoding == "rgb8" and msg.width == w and msg.height == ht and msg.step == 3 * w
                      and np.array_equal(msg.data, data[: 3 * w * ht]))
            else:
                k = [h["fx_px"], 0, h["cx_px"], 0, h["fy_px"], h["cy_px"], 0, 0, 1]
                p = [h["fx_px"], 0, h["cx_px"], 0, 0, h["fy_px"], h["cy_px"], 0, 0, 0, 1, 0]
                ok = (msg.width == w and msg.height == ht and np.allclose(msg.k, k) and np.allclose(msg.p, p)
                      and np.allclose(msg.r, np.eye(3).ravel()) and msg.distortion_model == "plumb_bob")
            if not ok:
                failures.append(f"{kind}: the message of stamp {stamp} differs from the daemon's answer {h}")
            seen[kind] += 1
    all_gids = [g for s in gids.values() for g in s]
    if any(len(s) != 1 for s in gids.values()) or len(set(all_gids)) != len(all_gids):
        failures.append(f"GIDs are not one per publisher: {gids}")
    checks["ros messages checked against the daemon"] = seen
    for kind, n in seen.items():
        if n == 0:
            failures.append(f"no {kind} message could be matched with a daemon answer "
                            f"({len(remote.received[kind])} received)")


def check_plain(remote, local, failures, checks):
    seen = {"disparity": 0, "depth_mm": 0}
    worst = 0.0
    for kind, source in (("plain_disparity", "disparity"), ("plain_depth_mm", "depth")):
        for key, payload, _, _ in remote.received[kind]:
            head, values = decode_compact(payload)
            entry = local.by_sequence(source, head["sequence"])
            if head["magic"] != b"SCVZ" or head["version"] != 1 or head["encoding"] != 1:
                failures.append(f"{kind}: header {head}")
                continue
            if entry is None:
                continue
            h, data = entry
            ref = data[: h["width"] * h["height"]].reshape(h["height"], h["width"])
            if source == "disparity":
                err = float(np.max(np.abs(values / head["counts"] - ref)))
                worst = max(worst, err)
                ok = head["counts"] == 256.0 and err <= 0.5 / 256 + 1e-6 and head["fx"] == np.float32(h["fx_px"])
            else:
                valid = np.isfinite(ref) & (ref > 0) & (ref * 1000 < 65535)
                ok = bool(np.all(np.abs(values[valid] - ref[valid] * 1000) <= 0.5 + 1e-3)) and bool(
                    np.all(values[~np.isfinite(ref)] == 0))
            if not ok:
                failures.append(f"{kind}: sequence {head['sequence']} differs from the daemon's answer")
            seen[source if source == "disparity" else "depth_mm"] += 1
    checks["plain messages checked"] = seen
    checks["plain disparity worst error px"] = worst
    for k, n in seen.items():
        if n == 0:
            failures.append(f"no plain {k} message matched a daemon answer")


def collect(remote, local, seconds, want=None):
    """Polls the local answers while the Zenoh callbacks fill `remote.received`."""
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        local.poll()
        if want and want():
            return True
        time.sleep(0.01)
    return not want


def flowing(remote, local, seconds, after_nanos):
    """Whether a ROS disparity message stamped after `after_nanos` (system clock) arrives within
    `seconds`."""
    store = remote.store

    def fresh():
        for _, payload, _, _ in remote.received["disparity"][-3:]:
            stamp = store.deserialize_cdr(payload, "stereo_msgs/msg/DisparityImage").header.stamp
            if stamp.sec * 10**9 + stamp.nanosec > after_nanos:
                return True
        return False

    return collect(remote, local, seconds, fresh)


SHIFT_PX = 8


def feed_checks(procs, bin_, router_ep, remote, failures, checks):
    """ROS 2 images in, disparity out: stamps, frame_id, f, T, values; bad inputs refused."""
    store = remote.store
    t = store.types
    hashes = {n: store.hash_rihs01(n) for n in ("sensor_msgs/msg/Image", "sensor_msgs/msg/CameraInfo")}
    procs.start("feed", [bin_("scv-zenoh"), "feed", "--stream", "ros", "--namespace", "/stereo",
                         "--disparity-topic", "disparity", "--node-name", "scv_disparity", "--no-plain",
                         "--connect", router_ep, "--listen", "tcp/127.0.0.1:0", "--report-every", "0.5"])
    if not procs.wait_log("feed", "publishing", 20):
        failures.append(f"scv-zenoh feed did not start: {procs.log('feed')}")
        return
    got = []
    sub = remote.session.declare_subscriber(
        "0/stereo/disparity/stereo_msgs::msg::dds_::DisparityImage_/*",
        lambda s: got.append(store.deserialize_cdr(s.payload.to_bytes(), "stereo_msgs/msg/DisparityImage")))
    pubs = {}
    for side in ("left", "right"):
        for what, typename in (("image_rect", "sensor_msgs/msg/Image"), ("camera_info", "sensor_msgs/msg/CameraInfo")):
            pkg, _, name = typename.split("/")
            key = f"0/stereo/{side}/{what}/{pkg}::msg::dds_::{name}_/{hashes[typename]}"
            # Blocking congestion control: this test's inputs must all arrive (a camera driver
            # would rather drop, as the bridge does).
            pubs[side, what] = remote.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
    seqs = {k: 0 for k in pubs}
    gid = [zenoh.ext.UInt8(b) for b in range(16)]

    def put(side, what, payload, attachment=None):
        seqs[side, what] += 1
        if attachment is None:
            attachment = zenoh.ext.z_serialize((zenoh.ext.Int64(seqs[side, what]), zenoh.ext.Int64(time.time_ns()), gid))
        pubs[side, what].put(payload, attachment=attachment)

    Header, Time = t["std_msgs/msg/Header"], t["builtin_interfaces/msg/Time"]

    def image(stamp, frame_id, pixels, encoding="rgb8"):
        pixels = np.ascontiguousarray(pixels)
        h, w = pixels.shape[:2]
        msg = t["sensor_msgs/msg/Image"](header=Header(stamp=stamp, frame_id=frame_id), height=h, width=w,
                                         encoding=encoding, is_bigendian=0, step=pixels.strides[0],
                                         data=np.ascontiguousarray(pixels).reshape(-1).view(np.uint8))
        return bytes(store.serialize_cdr(msg, "sensor_msgs/msg/Image"))

    def camera_info(stamp, frame_id, tx):
        cx, cy = WIDTH / 2 - 0.5, HEIGHT / 2 - 0.5
        roi = t["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        msg = t["sensor_msgs/msg/CameraInfo"](
            header=Header(stamp=stamp, frame_id=frame_id), height=HEIGHT, width=WIDTH, distortion_model="plumb_bob",
            d=np.zeros(5), k=np.array([FOCAL_PX, 0, cx, 0, FOCAL_PX, cy, 0, 0, 1.0]), r=np.eye(3).ravel(),
            p=np.array([FOCAL_PX, 0, cx, tx, 0, FOCAL_PX, cy, 0, 0, 0, 1, 0.0]), binning_x=0, binning_y=0, roi=roi)
        return bytes(store.serialize_cdr(msg, "sensor_msgs/msg/CameraInfo"))

    rng = np.random.default_rng(3)
    texture = rng.integers(0, 256, size=(HEIGHT, WIDTH + SHIFT_PX, 3), dtype=np.uint8)
    # Smooth it a little so that the network sees texture, not noise.
    texture = ((texture.astype(np.uint16) + np.roll(texture, 1, 1) + np.roll(texture, 1, 0)) // 3).astype(np.uint8)
    left_px, right_px = texture[:, :-SHIFT_PX], texture[:, SHIFT_PX:]
    sent = []

    def send_pair(stamp):
        put("left", "camera_info", camera_info(stamp, "stereo_left", 0.0))
        put("right", "camera_info", camera_info(stamp, "stereo_right", -FOCAL_PX * BASELINE_M))
        put("left", "image_rect", image(stamp, "stereo_left", left_px))
        put("right", "image_rect", image(stamp, "stereo_right", right_px))
        sent.append((stamp.sec, stamp.nanosec))

    # Wait until the feed's subscriptions are known to the router.
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        toks = remote.tokens()
        if sum("/MS/" in k and "%stereo%" in k for k in toks) >= 4:
            break
        time.sleep(0.2)
    checks["feed subscription tokens"] = sorted(k.split("/")[9] for k in toks if "/MS/" in k)
    now = time.time_ns()
    for i in range(6):
        ns = now + i * 200_000_000
        send_pair(Time(sec=ns // 10**9, nanosec=ns % 10**9))
        time.sleep(0.2)
    # A replayed stamp of long ago comes back exactly too.
    send_pair(Time(sec=1000, nanosec=123456789))
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and not any((m.header.stamp.sec, m.header.stamp.nanosec) == sent[-1] for m in got):
        time.sleep(0.05)
    stamps = [(m.header.stamp.sec, m.header.stamp.nanosec) for m in got]
    checks["feed: pairs sent, disparities back"] = (len(sent), len(got))
    if not got or any(s not in sent for s in stamps) or sent[-1] not in stamps:
        failures.append(f"feed: disparity stamps {stamps} are not the stamps sent {sent}")
    good = True
    for m in got:
        d = np.frombuffer(m.image.data.tobytes(), "<f4").reshape(m.image.height, m.image.width)
        inner = d[16:-16, 24:-16]
        med = float(np.median(inner))
        good &= (m.header.frame_id == "stereo_left" and m.image.header.frame_id == "stereo_left"
                 and (m.image.width, m.image.height) == (WIDTH, HEIGHT) and abs(m.f - FOCAL_PX) < 1e-3
                 and abs(m.t - BASELINE_M) < 1e-6 and abs(med - SHIFT_PX) < 1.0)
        checks["feed: median disparity px"] = med
    if not good:
        failures.append("feed: a disparity's frame_id, size, f, T or values are wrong "
                        f"(median {checks.get('feed: median disparity px')}, f {got[-1].f if got else None}, "
                        f"t {got[-1].t if got else None}, frame_id {got[-1].header.frame_id if got else None})")

    # Bad inputs: refused, counted, and feeding goes on.
    ok_image = image(Time(sec=5, nanosec=0), "stereo_left", left_px)
    put("left", "image_rect", ok_image[: len(ok_image) // 2])
    put("left", "image_rect", image(Time(sec=6, nanosec=0), "stereo_left", np.zeros((HEIGHT, WIDTH, 2), np.uint8),
                                    encoding="16UC1"))
    put("left", "image_rect", ok_image, attachment=zenoh.ZBytes(b"\x01\x02\x03"))
    put("left", "image_rect", image(Time(sec=7, nanosec=0), "stereo_left", left_px[:, :160]))
    put("right", "image_rect", image(Time(sec=7, nanosec=0), "stereo_right", right_px))
    time.sleep(1.0)
    n_before = len(got)
    send_pair(Time(sec=2000, nanosec=1))
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline and len(got) == n_before:
        time.sleep(0.05)
    if len(got) == n_before or (got[-1].header.stamp.sec, got[-1].header.stamp.nanosec) != (2000, 1):
        failures.append("feed: no disparity for a good pair after the bad inputs")
    time.sleep(1.2)
    lines = [ln for ln in procs.log("feed").splitlines() if ln.startswith("feed: ")]
    last = lines[-1] if lines else ""
    checks["feed counters"] = last
    counts = dict(re.findall(r"(malformed|bad encoding|bad attachment|mismatched) (\d+)", last))
    if any(int(counts.get(k, 0)) < 1 for k in ("malformed", "bad encoding", "bad attachment", "mismatched")):
        failures.append(f"feed: bad inputs not all counted: {last!r}")
    for what in ("16UC1", "attachment", "differ", "claims 230400 elements"):
        if what not in procs.log("feed"):
            failures.append(f"feed: no log line naming {what!r}: {procs.log('feed')[-1500:]}")
    if procs.procs["feed"].poll() is not None:
        failures.append("feed: scv-zenoh feed exited")
    sub.undeclare()
    procs.stop("feed")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bin-dir", required=True, help="where scvd, scv and scv-zenoh are")
    ap.add_argument("--work", required=True)
    ap.add_argument("--model", help="weights for scvd serve (default: the embedded model)")
    args = ap.parse_args()
    os.makedirs(args.work, exist_ok=True)
    domain = f"zenoh{os.getpid()}"
    env = dict(os.environ, SCV_DOMAIN=domain, IOX2_LOG_LEVEL="Warn")
    env.pop("ZENOH_SESSION_CONFIG_URI", None)
    bin_ = lambda n: os.path.join(args.bin_dir, n)  # noqa: E731
    left, right = write_calibration(args.work)
    port = free_port()
    router_ep = f"tcp/127.0.0.1:{port}"
    procs = Procs(args.work, env)
    failures, checks = [], {}
    serve = [bin_("scvd"), "serve", "--stream", STREAM, "--stream", "ros", "--calibration", f"{STREAM}={left},{right}", "--threads", "1"]
    if args.model:
        serve += ["--model", args.model]
    try:
        procs.start("router", [sys.executable, os.path.join(HERE, "zenoh_router.py"), "--listen", router_ep])
        if not procs.wait_log("router", "router up", 20):
            raise SystemExit(f"the Zenoh router did not start: {procs.log('router')}")
        procs.start("scvd", serve)
        procs.start("camera", [bin_("scv"), "stream", "--stream", STREAM, "--synthetic", "--size",
                               f"{WIDTH}x{HEIGHT}", "--rate", "8", "--wait", "60", "--quiet"])
        procs.start("bridge", [bin_("scv-zenoh"), "publish", "--connect", router_ep, "--listen",
                               "tcp/127.0.0.1:0", "--report-every", "2"])
        if not procs.wait_log("bridge", "publishing", 20):
            raise SystemExit(f"scv-zenoh did not start: {procs.log('bridge')}")
        local = Local(domain)
        remote = Remote(router_ep)

        # Everything arrives: tokens, ROS topics, plain keys.
        ok = collect(remote, local, 60, lambda: all(len(remote.received[k]) >= 6 for k in remote.received))
        checks["received"] = {k: len(v) for k, v in remote.received.items()}
        if not ok:
            failures.append(f"not every topic and key arrived within 60 s: {checks['received']}")
        check_tokens(remote.tokens(), remote, failures, checks)
        check_ros(remote, local, failures, checks)
        check_plain(remote, local, failures, checks)
        checks["type hashes (rosbags)"] = remote.hashes
        # The Python example for non-ROS consumers (client/python/zenoh_subscribe.py).
        saved = os.path.join(args.work, "example.npy")
        ex = subprocess.Popen([sys.executable, os.path.join(ROOT, "client", "python", "zenoh_subscribe.py"),
                               "--connect", router_ep, "--stream", STREAM, "--count", "2", "--save", saved],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
        while ex.poll() is None:
            local.poll()
            time.sleep(0.01)
        example_out = ex.stdout.read()
        local.poll()
        entry = None
        if ex.returncode == 0:
            with open(saved.replace(".npy", ".json")) as f:
                head = json.load(f)
            entry = local.by_sequence("disparity", head["sequence"])
        if entry is None:
            failures.append(f"zenoh_subscribe.py failed or its map matched no answer: {example_out[-600:]}")
        else:
            h, data = entry
            err = float(np.max(np.abs(np.load(saved) - data[: h["width"] * h["height"]].reshape(h["height"], h["width"]))))
            checks["zenoh_subscribe.py worst error px"] = err
            if err > 0.5 / 256 + 1e-6:
                failures.append(f"zenoh_subscribe.py's map differs from the daemon's by {err} px")
        feed_checks(procs, bin_, router_ep, remote, failures, checks)

        # The router dies and comes back: the bridge (a peer) and this client reconnect.
        procs.stop("router", signal.SIGKILL)
        time.sleep(1.0)
        procs.start("router", [sys.executable, os.path.join(HERE, "zenoh_router.py"), "--listen", router_ep])
        procs.wait_log("router", "router up", 20)
        t0, restarted = time.monotonic(), time.time_ns()
        back = flowing(remote, local, 30, restarted)
        checks["router restart: disparity again after s"] = round(time.monotonic() - t0, 2) if back else None
        if not back:
            failures.append("after the router restarted no disparity arrived within 30 s")

        # The remote subscriber goes away and a new one comes: the bridge stops putting when nobody
        # matches and starts again for the newcomer.
        remote.session.close()
        time.sleep(1.5)
        old_hashes = remote.hashes
        remote = Remote(router_ep)
        t0, rejoined = time.monotonic(), time.time_ns()
        back = flowing(remote, local, 30, rejoined)
        checks["remote peer restart: disparity again after s"] = round(time.monotonic() - t0, 2) if back else None
        if not back or remote.hashes != old_hashes:
            failures.append("after the remote subscriber came back no disparity arrived within 30 s")

        # The daemon restarts under the running bridge.
        procs.stop("scvd")
        procs.stop("camera")
        procs.start("scvd", serve)
        procs.start("camera", [bin_("scv"), "stream", "--stream", STREAM, "--synthetic", "--size",
                               f"{WIDTH}x{HEIGHT}", "--rate", "8", "--wait", "60", "--quiet"])
        t0, restarted = time.monotonic(), time.time_ns()
        local.open()
        back = flowing(remote, local, 60, restarted)
        checks["daemon restart: disparity again after s"] = round(time.monotonic() - t0, 2) if back else None
        if not back:
            failures.append(f"after scvd restarted no disparity arrived within 60 s: {procs.log('bridge')[-800:]}")

        # The bridge dies: the daemon serves on.
        procs.stop("bridge", signal.SIGKILL)
        before = sum(len(v) for v in local.answers.values())
        local.answers = {k: {} for k in local.answers}
        collect(remote, local, 3)
        after = len(local.answers["disparity"])
        checks["answers in 3 s after the bridge was killed"] = after
        if after == 0 or procs.procs["scvd"].poll() is not None:
            failures.append(f"scvd stopped answering after the bridge was killed (had {before})")
        remote.session.close()
    finally:
        procs.stop_all()
    print(json.dumps(dict(checks=checks, failures=failures), default=str))
    sys.exit(1 if failures else 0)


if __name__ == "__main__":
    main()

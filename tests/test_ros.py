"""The ROS 1 node (clients/ros, rice_ros) with the real parts: rosmaster, the node, a RICE server on loopback.

This test process is a ROS node too: it plays frames (the demo frame, a real YCB-Video frame) on camera topics
and subscribes to what the node under test publishes. The node runs as its own process (``python -m
rice_ros.node``, and once through ``roslaunch`` with the shipped launch file), finding Debian's ROS packages
through rice_ros.rospath. Needs Debian's python3-rospy, python3-rosmaster, python3-sensor-msgs,
python3-message-filters (``make ros-deps``); skips, saying so, where they are not installed.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
ROS_PKG = REPO / "clients" / "ros"
sys.path.append(str(ROS_PKG))

from rice_ros import convert as C  # noqa: E402
from rice_ros.rospath import ensure_ros  # noqa: E402

try:
    ensure_ros()
except ImportError as e:
    pytest.skip(f"ROS 1 Python packages not installed ({e}); `make ros-deps` installs them as root",
                allow_module_level=True)
if shutil.which("rosmaster") is None:
    pytest.skip("rosmaster not installed (Debian python3-rosmaster; `make ros-deps`)", allow_module_level=True)

import rospy  # noqa: E402
from sensor_msgs.msg import CameraInfo, Image  # noqa: E402
from std_msgs.msg import Header, String  # noqa: E402

from helpers import ServeProcess, metric, wait_for  # noqa: E402
from rice_client import GrpcClient  # noqa: E402
from rice_ros.srv import RefineFrame, RefineFrameRequest  # noqa: E402

DEMO = REPO / "rice_engine" / "assets" / "demo"
SMALL = {"iterations": 1, "branch": 2}  # a cheap tree: well under a second per frame on one CPU thread
LOOSE = {**SMALL, "margin": -1.0, "add_margin": -1.0, "merge_margin": -1.0,
         "delete_margin": -1.0}  # every child is kept: the labels change, so the tree parameters must have come through
# the node's interpreter: this one (the project venv; ROS from Debian's dist-packages through rice_ros.rospath), or
# e.g. a `python3 -m venv --system-site-packages` venv of Debian's Python with rice-client and rice-ros installed
PYTHON = os.environ.get("RICE_ROS_PYTHON", sys.executable)
YCBV_INTRINSICS = (1066.778, 1067.487, 312.9869, 241.3109)  # YCB-Video camera 1 (videos 0000-0059)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# --------------------------------------------------------------------------- rosmaster + this process as a node
@pytest.fixture(scope="module")
def ros(tmp_path_factory):
    port = free_port()
    home = tmp_path_factory.mktemp("ros_home")
    env = {**os.environ, "ROS_MASTER_URI": f"http://127.0.0.1:{port}", "ROS_IP": "127.0.0.1", "ROS_HOME": str(home),
           "ROS_LOG_DIR": str(home / "log")}
    env.pop("ROS_HOSTNAME", None)
    master = subprocess.Popen(["rosmaster", "--core", "-p", str(port)], env=env, stdout=subprocess.DEVNULL,
                              stderr=subprocess.STDOUT)
    import rosgraph

    def up() -> bool:
        try:
            rosgraph.Master("/rice_test", master_uri=env["ROS_MASTER_URI"]).getPid()
            return True
        except Exception:  # noqa: BLE001
            return False

    assert wait_for(up, 30, 0.1), "rosmaster did not start"
    keys = ("ROS_MASTER_URI", "ROS_IP", "ROS_HOME", "ROS_LOG_DIR", "ROS_LOG_FILENAME")
    saved_env = {k: os.environ.get(k) for k in keys}
    os.environ.update({k: env[k] for k in keys[:4]})
    root = logging.getLogger()
    saved_log = (root.level, list(root.handlers))
    rospy.init_node("rice_test", anonymous=True, disable_signals=True)
    root.setLevel(saved_log[0])  # rospy's logging configuration must not outlive this module's tests
    root.handlers[:] = saved_log[1]
    yield env
    rospy.signal_shutdown("tests done")
    master.terminate()
    master.wait(10)
    for k, v in saved_env.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


class Node:
    """The node under test as a process (``python -m rice_ros.node``), its outputs collected here."""

    def __init__(self, env: dict, name: str, ns: str, params: dict, *, initial: bool = False,
                 launch: bool = False, launch_args: dict | None = None):
        self.name, self.ns, self.use_initial = name, ns, initial
        for k, v in {**params, "use_initial": initial}.items():
            rospy.set_param(f"/{name}/{k}", v)
        penv = {**env, "PYTHONPATH": os.pathsep.join([str(ROS_PKG), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)}
        if launch:  # the shipped launch file, RealSense's topics under /<camera>
            penv["ROS_PACKAGE_PATH"] = str(ROS_PKG)
            args = [f"{k}:={v}" for k, v in {"python": PYTHON, "node_name": name, **(launch_args or {})}.items()]
            cmd = ["roslaunch", "rice_ros", "refiner.launch", *args]
            self.topics = {"rgb": f"{ns}/color/image_raw", "depth": f"{ns}/aligned_depth_to_color/image_raw",
                           "camera_info": f"{ns}/color/camera_info"}
        else:
            self.topics = {"rgb": f"{ns}/rgb", "depth": f"{ns}/depth", "camera_info": f"{ns}/camera_info"}
            if initial:
                self.topics["initial"] = f"{ns}/initial"
            cmd = [PYTHON, "-m", "rice_ros.node", f"__name:={name}",
                   *(f"{k}:={v}" for k, v in self.topics.items())]
        self.log_path = Path(env["ROS_HOME"]) / f"{name}.out"
        self.log = open(self.log_path, "w")
        self.proc = subprocess.Popen(cmd, env=penv, cwd=REPO, stdout=self.log, stderr=subprocess.STDOUT,
                                     start_new_session=True)
        self.lock = threading.Lock()
        self.got: dict[str, list] = {"labels": [], "uncertainty": [], "overlay": [], "objects": [], "stats": []}
        types = {"labels": Image, "uncertainty": Image, "overlay": Image, "objects": String, "stats": String}
        self.subs = [rospy.Subscriber(f"/{name}/{k}", t, self._cb(k), queue_size=100, buff_size=1 << 25)
                     for k, t in types.items()]
        self.pubs = {k: rospy.Publisher(v, CameraInfo if k == "camera_info" else Image, queue_size=50)
                     for k, v in self.topics.items()}
        try:
            try:
                rospy.wait_for_service(f"/{name}/refine_frame", timeout=60)
            except rospy.ROSException:
                raise AssertionError("the node did not come up:\n" + self.output()) from None
            ok = wait_for(lambda: all(p.get_num_connections() > 0 for p in self.pubs.values())
                          and all(s.get_num_connections() > 0 for s in self.subs), 30, 0.05)
            assert ok, "the node did not connect to the topics:\n" + self.output()
        except BaseException:
            self.close()  # never leave the node's process behind
            raise

    def _cb(self, key: str):
        def cb(msg) -> None:
            with self.lock:
                self.got[key].append((time.monotonic(), msg))
        return cb

    def output(self) -> str:
        if not self.log.closed:
            self.log.flush()
        return self.log_path.read_text()[-4000:]

    def publish(self, rgb: np.ndarray, depth: dict, intrinsics, stamp: rospy.Time, initial: np.ndarray | None = None,
                rgb_encoding: str = "rgb8", frame_id: str = "camera_color_optical_frame", seq: int = 0) -> None:
        hdr = Header(stamp=stamp, frame_id=frame_id, seq=seq)
        im = rgb if rgb_encoding == "rgb8" else np.ascontiguousarray(rgb[..., ::-1])
        h, w = rgb.shape[:2]
        self.pubs["camera_info"].publish(CameraInfo(header=hdr, **C.camera_info_fields(w, h, intrinsics)))
        self.pubs["depth"].publish(Image(header=hdr, **depth))
        if initial is not None:
            self.pubs["initial"].publish(Image(header=hdr, **C.labels_fields(initial)))
        self.pubs["rgb"].publish(Image(header=hdr, **C.image_fields(im, rgb_encoding)))

    def results(self, key: str = "labels") -> list:
        with self.lock:
            return list(self.got[key])

    def result_for(self, stamp: rospy.Time, key: str = "labels", timeout: float = 60.0):
        def find():
            for _, m in self.results(key):
                st = json.loads(m.data)["stamp"] if key == "objects" else None
                if (st == {"sec": stamp.secs, "nanosec": stamp.nsecs}) if st else (m.header.stamp == stamp):
                    return m
            return None
        wait_for(lambda: find() is not None, timeout, 0.05)
        m = find()
        assert m is not None, f"no {key} for the frame at {stamp.to_sec():.3f}:\n" + self.output()
        return m

    def stats(self) -> dict:
        r = self.results("stats")
        return json.loads(r[-1][1].data) if r else {}

    def alive(self) -> bool:
        return self.proc.poll() is None

    def close(self) -> None:
        for s in getattr(self, "subs", []):
            s.unregister()
        for p in getattr(self, "pubs", {}).values():
            p.unregister()
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGINT)
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(5)
        self.log.close()


@pytest.fixture
def node_factory(ros):
    nodes: list[Node] = []

    def make(*a, **kw) -> Node:
        n = Node(ros, *a, **kw)
        nodes.append(n)
        return n

    yield make
    for n in nodes:
        n.close()


# --------------------------------------------------------------------------- frames
def demo_frame() -> dict:
    from rice_engine import io as rio

    meta = json.loads((DEMO / "meta.json").read_text())
    i = meta["intrinsics"]
    return {"rgb": rio.read_rgb(DEMO / "rgb.png"), "depth_u16": _png16(DEMO / "depth.png"),
            "initial": rio.read_labels(DEMO / "initial.png"), "intrinsics": (i["fx"], i["fy"], i["cx"], i["cy"]),
            "depth_scale": meta["depth_scale"]}


def _png16(path: Path) -> np.ndarray:
    import cv2

    a = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert a is not None and a.dtype == np.uint16, path
    return a


def ycbv_frame(root: Path) -> dict:
    from rice_engine import io as rio

    color = sorted(root.glob("*/*-color.png"))[0]
    depth_u16 = _png16(color.with_name(color.name.replace("-color", "-depth")))
    return {"rgb": rio.read_rgb(color), "depth_m": depth_u16.astype(np.float32) * np.float32(0.0001),
            "intrinsics": YCBV_INTRINSICS, "name": f"{color.parent.name}/{color.name}"}


def stub_frame(h: int = 96, w: int = 128) -> dict:
    from service.testing import synthetic_frame

    rgb, depth, initial, intrinsics = synthetic_frame(h, w, 3, seed=0)
    return {"rgb": rgb, "depth": C.depth_fields(depth, "32FC1"), "initial": initial, "intrinsics": intrinsics}


def assert_same_output(node: Node, stamp: rospy.Time, want, rgb: np.ndarray, frame_id: str) -> None:
    labels = node.result_for(stamp, "labels")
    got = C.labels_from_image(labels)
    assert labels.encoding == "16UC1" and labels.header.frame_id == frame_id
    assert np.array_equal(got, want.labels), "the node's labels differ from the gRPC client's"
    assert want.labels.max() > 0
    unc = node.result_for(stamp, "uncertainty")
    assert unc.encoding == "32FC1"
    assert np.array_equal(C.image_to_array(unc), want.uncertainty)
    objs = json.loads(node.result_for(stamp, "objects").data)
    assert objs["frame_id"] == frame_id and objs["num_objects"] == want.num_objects
    assert [(o["id"], o["area"], o["bbox"], o["uncertain"]) for o in objs["objects"]] == \
        [(o["id"], o["area"], list(o["bbox"]), o["uncertain"]) for o in want.objects]
    assert np.allclose([o["confidence"] for o in objs["objects"]], [o["confidence"] for o in want.objects])
    assert all(set(o["doubts"]) == {"delete", "split", "merge"} for o in objs["objects"])
    assert objs["latency_s"] > 0 and objs["model_version"] == want.model_version and objs["stats"] == want.stats
    ov = node.result_for(stamp, "overlay")
    img = C.rgb_from_image(ov)
    assert ov.encoding == "rgb8" and img.shape == rgb.shape
    fg = want.labels > 0
    assert np.abs(img[fg].astype(int) - rgb[fg]).mean() > 5, "the overlay does not show the objects"


def test_generated_service_type_matches_its_srv_file(tmp_path) -> None:
    """rice_ros/srv/_RefineFrame.py is what genpy makes of srv/RefineFrame.srv (tools/gen_srv.py)."""
    subprocess.run([PYTHON, str(ROS_PKG / "tools" / "gen_srv.py"), str(tmp_path)], check=True, timeout=60)
    assert (tmp_path / "_RefineFrame.py").read_text() == (ROS_PKG / "rice_ros" / "srv" / "_RefineFrame.py").read_text()
    assert RefineFrameRequest().rgb._type == "sensor_msgs/Image" and RefineFrame._type == "rice_ros/RefineFrame"


# --------------------------------------------------------------------------- the real engine
@pytest.fixture(scope="module")
def engine_server(real_service):
    """conftest's session-wide ``rice serve`` with the shipped engine (shared with the browser and C++ tests)."""
    return real_service


def test_node_publishes_what_the_grpc_client_gets_demo_frame_and_service(engine_server, node_factory) -> None:
    d = demo_frame()
    node = node_factory("rice_demo", "/cam_demo", {"target": engine_server.grpc, "seed": 0, "deadline_ms": 100000,
                                                   "tree": LOOSE}, initial=True)
    stamp = rospy.Time(1000, 250_000_000)
    node.publish(d["rgb"], C.image_fields(d["depth_u16"], "16UC1"), d["intrinsics"], stamp, initial=d["initial"],
                 frame_id="demo_optical")
    with GrpcClient(engine_server.grpc) as g:
        want = g.refine(rgb=d["rgb"], depth=d["depth_u16"], initial=d["initial"], intrinsics=d["intrinsics"],
                        depth_scale=d["depth_scale"], seed=0, params=LOOSE, deadline_ms=100000, timeout_s=300)
    assert not want.partial
    assert_same_output(node, stamp, want, d["rgb"], "demo_optical")
    with GrpcClient(engine_server.grpc) as g:  # the ROS parameter ~tree reached the service
        small = g.refine(rgb=d["rgb"], depth=d["depth_u16"], initial=d["initial"], intrinsics=d["intrinsics"],
                         depth_scale=d["depth_scale"], seed=0, params=SMALL, deadline_ms=100000, timeout_s=300)
    assert small.stats["accepted"] < want.stats["accepted"], (small.stats, want.stats)

    # the service refines one given frame, synchronously, with the same answer
    call = rospy.ServiceProxy("/rice_demo/refine_frame", RefineFrame)
    hdr = Header(stamp=rospy.Time(7, 0), frame_id="demo_optical")
    h, w = d["rgb"].shape[:2]
    req = RefineFrameRequest(rgb=Image(header=hdr, **C.rgb_fields(d["rgb"])),
                             depth=Image(header=hdr, **C.image_fields(d["depth_u16"], "16UC1")),
                             camera_info=CameraInfo(header=hdr, **C.camera_info_fields(w, h, d["intrinsics"])),
                             initial=Image(header=hdr, **C.labels_fields(d["initial"])))
    res = call(req)
    assert res.error == "", res.error
    assert res.labels.header.stamp == hdr.stamp and res.labels.header.frame_id == "demo_optical"
    assert np.array_equal(C.labels_from_image(res.labels), want.labels)
    assert np.array_equal(C.image_to_array(res.uncertainty), want.uncertainty)
    assert len(json.loads(res.objects)["objects"]) == want.num_objects and res.overlay.encoding == "rgb8"
    # a bad frame is answered with the reason, not a broken service
    bad = call(RefineFrameRequest(rgb=req.rgb, depth=req.depth, camera_info=CameraInfo(), initial=req.initial))
    assert "camera_info" in bad.error and bad.labels.height == 0
    assert node.alive()


@pytest.mark.parametrize("segmenter", ["local", "service"])
def test_node_on_a_real_ycbv_frame_bgr8_metres_and_no_initial(engine_server, node_factory, ycbv_root,
                                                              segmenter) -> None:
    """No initial topic: the bundled classical segmenter makes the initial segmentation, in the node
    (``~segmenter:=local``) or in the service's worker (``service``: the request carries no initial), and the
    service refines it; 32FC1 depth, bgr8 colour (what many drivers publish). Either way the same answer."""
    from rice_engine.initial import segment
    from rice_engine.types import Frame, Intrinsics

    f = ycbv_frame(ycbv_root)
    node = node_factory(f"rice_ycbv_{segmenter}", f"/cam_ycbv_{segmenter}",
                        {"target": engine_server.grpc, "seed": 0, "deadline_ms": 100000, "tree": SMALL,
                         "segmenter": segmenter})
    stamp = rospy.Time(2000, 5)
    node.publish(f["rgb"], C.depth_fields(f["depth_m"], "32FC1"), f["intrinsics"], stamp, rgb_encoding="bgr8",
                 frame_id="ycbv")
    initial = segment(Frame(rgb=f["rgb"], depth=f["depth_m"], intrinsics=Intrinsics(*f["intrinsics"])))
    assert initial.max() >= 2, f"the segmenter found nothing in {f['name']}: the comparison would prove little"
    with GrpcClient(engine_server.grpc) as g:
        want = g.refine(rgb=f["rgb"], depth=f["depth_m"], initial=initial, intrinsics=f["intrinsics"], seed=0,
                        params=SMALL, deadline_ms=100000, timeout_s=300)
    assert_same_output(node, stamp, want, f["rgb"], "ycbv")
    if os.environ.get("RICE_ROS_OVERLAY_PNG"):  # docs/ros_overlay.png: what rviz shows of ~overlay
        from PIL import Image as PILImage

        PILImage.fromarray(C.rgb_from_image(node.result_for(stamp, "overlay"))).save(os.environ["RICE_ROS_OVERLAY_PNG"])


# --------------------------------------------------------------------------- the stub engine: timing and faults
def play(node: Node, frame: dict, n: int, hz: float, first: int = 0, until=None) -> list[tuple[rospy.Time, float]]:
    """Publish ``n`` frames at ``hz``, stamped now (ROS time), sequence numbers from ``first``; returns (stamp,
    monotonic send time) per frame."""
    sent = []
    period = 1.0 / hz
    start = time.monotonic()
    for i in range(first, first + n):
        stamp = rospy.Time.now()
        node.publish(frame["rgb"], frame["depth"], frame["intrinsics"], stamp, initial=frame.get("initial"), seq=i)
        sent.append((stamp, time.monotonic()))
        if until is not None and until():
            break
        time.sleep(max(0.0, start + (i - first + 1) * period - time.monotonic()))
    return sent


@pytest.fixture(scope="module")
def stub():
    """The stub engine, one worker, one waiting place: ``fault_seed("sleep", ms)`` makes a frame take ms."""
    s = ServeProcess(["--workers-per-device", "1", "--queue-size", "1"])
    yield s
    s.close()


def test_slow_refinement_drops_old_frames_instead_of_queueing(stub, node_factory) -> None:
    from service.testing import fault_seed

    work_s = 0.4
    srv = stub
    node = node_factory("rice_slow", "/cam_slow", {"target": srv.grpc, "deadline_ms": 10000,
                                                   "seed": str(fault_seed("sleep", int(work_s * 1000)))},
                        initial=True)
    frame = stub_frame()
    sent = play(node, frame, 30, 20.0)  # 1.5 s of camera at 20 Hz; the service manages ~2.5 frames a second
    last_stamp, last_sent = sent[-1]
    got_last = node.result_for(last_stamp, timeout=10)
    arrived = next(t for t, m in node.results() if m is got_last)
    results = [m.header.stamp for _, m in node.results()]
    assert wait_for(lambda: node.stats().get("refined") == len(results)
                    and node.stats().get("received") == len(sent), 5)
    st = node.stats()
    # the newest frame is refined about one refinement after it was sent, not after a queue of older ones
    assert arrived - last_sent < 3 * work_s + 0.5, arrived - last_sent
    assert 2 <= len(results) <= 1.5 / work_s + 3, len(results)
    assert results == sorted(results) and len(set(results)) == len(results)
    assert st["dropped"] == len(sent) - len(results) >= 20, st
    assert st["failed"] == 0 and st["retries"] == 0
    lags = [json.loads(m.data)["lag_s"] for _, m in node.results("objects")]
    assert max(lags) < 3 * work_s + 0.5, lags  # the lag stays one refinement long; a queue would make it grow


def test_server_down_and_back_loses_only_frames_sent_while_down(node_factory) -> None:
    port = free_port()
    # the retry hint (NoHealthyWorker while it starts) as short as the node's own back-off: the node honours it
    args = ["--workers-per-device", "1", "--grpc-port", str(port), "--weights", "work_ms=10", "--retry-after-s", "0.3"]
    srv = ServeProcess(args)
    retry_max = 0.3
    node = node_factory("rice_outage", "/cam_outage", {"target": f"127.0.0.1:{port}", "deadline_ms": 5000,
                                                       "retry_max_s": retry_max, "retry_min_s": 0.05}, initial=True)
    frame = stub_frame()
    warm = play(node, frame, 1, 1.0)  # the first call also opens the channel: not part of what is measured
    node.result_for(warm[0][0], timeout=10)
    hz = 5.0
    before = play(node, frame, 8, hz, first=1)
    killed = time.monotonic()
    srv.close()  # SIGKILL: the server is gone mid-stream
    down = play(node, frame, 6, hz, first=9)  # nothing listens on the port now
    holder: dict = {}
    starter = threading.Thread(target=lambda: holder.setdefault("srv", ServeProcess(args)))
    starter.start()
    # while it starts (up some time before the test can tell): no claim on these frames
    during = play(node, frame, 200, hz, first=15, until=lambda: not starter.is_alive())
    starter.join()
    srv = holder["srv"]
    back = time.monotonic()
    try:
        first_after = 15 + len(during)
        after = play(node, frame, 8, hz, first=first_after + 1)
        node.result_for(after[-1][0], timeout=10)
        time.sleep(0.3)
        got = {m.header.stamp for _, m in node.results()}
        st = node.stats()
    finally:
        srv.close()
    assert node.alive()
    lost_before = [(i, round(t - killed, 3)) for i, (s, t) in enumerate(before) if s not in got and t < killed - 0.2]
    assert not lost_before, f"frames sent while the server was up were lost: {lost_before}"
    lost_after = [(i, round(t - back, 3)) for i, (s, t) in enumerate(after)
                  if s not in got and t > back + retry_max + 0.25]
    assert not lost_after, f"frames sent after the server came back were lost: {lost_after}\n{node.output()}"
    assert sum(s in got for s, _ in down) == 0, "frames sent while nothing listened came out"
    assert st["unavailable"] >= 1 and st["retries"] >= 1 and st["refined"] >= len(before) + len(after) - 4, st
    assert "refused a frame" in node.output() and "answers again" in node.output()


def test_overloaded_service_retry_hint_through_the_launch_file(stub, node_factory) -> None:
    """The shipped launch file (RealSense's topic names) starts the node; the server's queue is full when the frame
    comes: the node is told RESOURCE_EXHAUSTED with a retry hint, waits, retries and publishes."""
    from service.testing import fault_seed

    if shutil.which("roslaunch") is None:
        pytest.skip("roslaunch not installed (Debian python3-roslaunch; `make ros-deps`)")
    srv = stub
    node = node_factory("rice_launch", "/rs", {}, launch=True,
                        launch_args={"camera": "rs", "target": srv.grpc, "deadline_ms": 5000})
    frame = stub_frame()
    slow = dict(rgb=frame["rgb"], depth=C.depth_from_image(_msg(frame["depth"])), initial=frame["initial"],
                intrinsics=frame["intrinsics"], seed=fault_seed("sleep", 2500))

    def slow_call():
        with GrpcClient(srv.grpc) as g:
            return g.refine(**slow, timeout_s=30)

    with ThreadPoolExecutor(2) as ex:
        busy = [ex.submit(slow_call) for _ in range(2)]  # one on the worker, one waiting: the queue is full
        assert wait_for(lambda: metric(srv.url, "rice_workers_busy") == 1
                        and metric(srv.url, "rice_queue_depth") == 1, 10)
        stamp = rospy.Time(300, 0)
        t_sent = time.monotonic()
        node.publish(frame["rgb"], frame["depth"], frame["intrinsics"], stamp)
        assert wait_for(lambda: node.stats().get("overloaded", 0) >= 1, 10), node.output()
        msg = node.result_for(stamp, timeout=30)
        t_got = next(t for t, m in node.results() if m is msg)
        done = [f.result(30) for f in busy]
    assert wait_for(lambda: node.stats().get("refined") == 1, 5), node.stats()
    st = node.stats()
    assert all(not r.partial for r in done)
    assert t_got - t_sent > 2.0, "the frame came out before the queue had room"
    assert st["refined"] == 1 and st["failed"] == 0 and st["overloaded"] >= 1 and st["retries"] < 10, st
    import re

    waits = [float(w) for w in re.findall(r"Overloaded: [^\n]*retrying in ([0-9.]+) s", node.output())]
    assert waits and waits[0] >= 1.0, waits  # the server's hint (>= 1 s), not the node's first back-off (0.2 s)
    assert msg.header.frame_id == "camera_color_optical_frame"


def _msg(fields: dict):
    from types import SimpleNamespace

    return SimpleNamespace(**fields)

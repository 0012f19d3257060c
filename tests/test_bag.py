"""``rice bag``: ROS 1 and ROS 2 bags that this test writes (rosbags) through a real server on loopback.

The bag holds two synchronised frames (16UC1 depth, an initial-segmentation topic), an RGB image without a
depth partner and an unrelated topic; the output must hold every original message unchanged plus the refined
topics, whose labels equal what the Python gRPC client gets for the same frames. Also: a run killed half-way
resumes without refining again what it had done; ``--engine`` refines in this process like ``Refiner.refine``.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rosbags", reason="rosbags (pip, in the dev extras) reads and writes the bags")

from rosbags.highlevel import AnyReader  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

from helpers import ServeProcess, metric, wait_for  # noqa: E402
from rice_client import GrpcClient  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.append(str(REPO / "clients" / "ros"))
from rice_ros import convert as C  # noqa: E402

DEMO = REPO / "rice_engine" / "assets" / "demo"
RGB, DEPTH, INFO, INITIAL = ("/camera/color/image_raw", "/camera/aligned_depth_to_color/image_raw",
                             "/camera/color/camera_info", "/segmentation/initial")
SMALL = {"iterations": 1, "branch": 2}


def demo() -> dict:
    import cv2

    from rice_engine import io as rio

    meta = json.loads((DEMO / "meta.json").read_text())
    i = meta["intrinsics"]
    return {"rgb": rio.read_rgb(DEMO / "rgb.png"),
            "depth": cv2.imread(str(DEMO / "depth.png"), cv2.IMREAD_UNCHANGED),
            "initial": rio.read_labels(DEMO / "initial.png"), "intrinsics": (i["fx"], i["fy"], i["cx"], i["cy"])}


def frames() -> list[dict]:
    """Two frames: the demo frame and its mirror image (other labels, other objects' order)."""
    d = demo()
    m = {"rgb": np.ascontiguousarray(d["rgb"][:, ::-1]), "depth": np.ascontiguousarray(d["depth"][:, ::-1]),
         "initial": np.ascontiguousarray(d["initial"][:, ::-1]),
         "intrinsics": (d["intrinsics"][0], d["intrinsics"][1], d["rgb"].shape[1] - 1 - d["intrinsics"][2],
                        d["intrinsics"][3])}
    return [d, m]


def write_bag(path: Path, fmt: str, fr: list[dict], *, initial: bool = True) -> dict[str, int]:
    """Write ``fr`` at 10 Hz (stamps 50.0 s + k/10, bag time = stamp) plus an unpaired rgb image and a chatter
    topic; returns the message count per topic."""
    ros2 = fmt == "ros2"
    ts = get_typestore(Stores.ROS2_HUMBLE if ros2 else Stores.ROS1_NOETIC)
    T = ts.types
    Image, Info, String = T["sensor_msgs/msg/Image"], T["sensor_msgs/msg/CameraInfo"], T["std_msgs/msg/String"]
    Header, Time = T["std_msgs/msg/Header"], T["builtin_interfaces/msg/Time"]
    Roi = T["sensor_msgs/msg/RegionOfInterest"]
    ser = ts.serialize_cdr if ros2 else ts.serialize_ros1
    if ros2:
        from rosbags.rosbag2 import Writer

        w = Writer(path, version=8)
    else:
        from rosbags.rosbag1 import Writer

        w = Writer(path)

    def header(t_ns: int, seq: int) -> object:
        st = Time(sec=t_ns // 10**9, nanosec=t_ns % 10**9)
        return Header(stamp=st, frame_id="camera_color_optical_frame") if ros2 else \
            Header(seq=seq, stamp=st, frame_id="camera_color_optical_frame")

    def image(hdr, fields) -> object:
        return Image(header=hdr, **{**fields, "data": np.frombuffer(fields["data"], np.uint8)})

    def info(hdr, f) -> object:
        h, w_ = f["rgb"].shape[:2]
        fields = C.camera_info_fields(w_, h, f["intrinsics"], ros2=ros2)
        fields = {k: np.asarray(v, dtype=np.float64) if isinstance(v, list) else v for k, v in fields.items()}
        return Info(header=hdr, roi=Roi(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False), **fields)

    counts: dict[str, int] = {}
    with w:
        conns = {t: w.add_connection(t, mt, typestore=ts) for t, mt in
                 ((RGB, "sensor_msgs/msg/Image"), (DEPTH, "sensor_msgs/msg/Image"),
                  (INFO, "sensor_msgs/msg/CameraInfo"), (INITIAL, "sensor_msgs/msg/Image"),
                  ("/chatter", "std_msgs/msg/String"))}

        def put(topic, t_ns, msg, mt):
            w.write(conns[topic], t_ns, ser(msg, mt))
            counts[topic] = counts.get(topic, 0) + 1

        for k, f in enumerate(fr):
            t = 50 * 10**9 + k * 10**8
            hdr = header(t, k)
            put(INFO, t, info(hdr, f), "sensor_msgs/msg/CameraInfo")
            put(DEPTH, t + 1000, image(hdr, C.image_fields(f["depth"], "16UC1")), "sensor_msgs/msg/Image")
            if initial:
                put(INITIAL, t + 2000, image(hdr, C.labels_fields(f["initial"])), "sensor_msgs/msg/Image")
            put(RGB, t + 3000, image(hdr, C.rgb_fields(f["rgb"])), "sensor_msgs/msg/Image")
            put("/chatter", t + 4000, String(data=f"frame {k}"), "std_msgs/msg/String")
        t = 50 * 10**9 + len(fr) * 10**8 + 5 * 10**7  # an rgb image that no depth image pairs with
        put(RGB, t, image(header(t, 99), C.rgb_fields(fr[0]["rgb"])), "sensor_msgs/msg/Image")
    return counts


def read_bag(path: Path) -> dict[str, list]:
    """topic -> [(bag time, raw bytes, message)]."""
    ros2 = path.is_dir()
    out: dict[str, list] = {}
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE if ros2 else Stores.ROS1_NOETIC)) as r:
        for c, t, raw in r.messages():
            out.setdefault(c.topic, []).append((t, bytes(raw), r.deserialize(raw, c.msgtype)))
    return out


def rice_bag(*args: str, check: bool = True, **kw) -> subprocess.CompletedProcess:
    p = subprocess.run([sys.executable, "-m", "service.cli", "bag", *args, "--no-progress"], cwd=REPO,
                       capture_output=True, text=True, timeout=300, **kw)
    if check:
        assert p.returncode == 0, p.stderr[-3000:]
    return p


def summary(p: subprocess.CompletedProcess) -> dict:
    return json.loads(p.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def stub():
    s = ServeProcess(["--workers-per-device", "1"])
    yield s
    s.close()


@pytest.mark.parametrize("fmt", ["ros1", "ros2"])
def test_bag_round_trip_equals_the_service(stub, tmp_path, fmt) -> None:
    fr = frames()
    src = tmp_path / ("in.bag" if fmt == "ros1" else "in")
    dst = tmp_path / ("out.bag" if fmt == "ros1" else "out")
    counts = write_bag(src, fmt, fr)
    p = rice_bag(str(src), "--out", str(dst), "--target", stub.grpc, "--initial-topic", INITIAL, "--overlay",
                 "--seed", "3", "--param", "iterations=2")
    s = summary(p)
    assert s["frames"] == 2 and s["refined"] == 2 and s["unsynchronised"] == 1 and s["failed"] == 0, s
    assert s["format"] == fmt and s["topics"]["rgb"] == RGB and s["latency_s"]["p50"] > 0
    assert dst.exists() and not (tmp_path / f"{dst.name}.rice-partial").exists()

    src_msgs, out = read_bag(src), read_bag(dst)
    for topic, n in counts.items():  # the originals, unchanged
        assert [(t, raw) for t, raw, _ in out[topic]] == [(t, raw) for t, raw, _ in src_msgs[topic]], topic
        assert len(out[topic]) == n
    assert set(out) == set(counts) | {"/rice/labels", "/rice/uncertainty", "/rice/objects", "/rice/overlay"}
    rgb_times = [t for t, _, _ in src_msgs[RGB]][:2]
    with GrpcClient(stub.grpc) as g:
        for k, f in enumerate(fr):
            want = g.refine(rgb=f["rgb"], depth=f["depth"], initial=f["initial"], intrinsics=f["intrinsics"],
                            depth_scale=0.001, seed=3, params={"iterations": 2}, timeout_s=30)
            t, _, lab = out["/rice/labels"][k]
            assert t == rgb_times[k] and lab.header.stamp.sec == 50 and lab.header.frame_id == \
                "camera_color_optical_frame"
            assert lab.encoding == "16UC1"
            assert np.array_equal(C.labels_from_image(lab), want.labels), f"frame {k}: labels differ from the client's"
            unc = out["/rice/uncertainty"][k][2]
            assert unc.encoding == "32FC1" and np.array_equal(C.image_to_array(unc), want.uncertainty)
            doc = json.loads(out["/rice/objects"][k][2].data)
            assert doc["frame"] == k and [o["id"] for o in doc["objects"]] == [o["id"] for o in want.objects]
            assert [o["area"] for o in doc["objects"]] == [o["area"] for o in want.objects]
            ov = C.rgb_from_image(out["/rice/overlay"][k][2])
            assert ov.shape == f["rgb"].shape and not np.array_equal(ov, f["rgb"])
    # the stub engine answers a permutation of the initial ids that depends on the seed: the seed came through
    assert not np.array_equal(C.labels_from_image(out["/rice/labels"][0][2]), fr[0]["initial"])
    if fmt == "ros1":  # a second run over the same OUT refuses rather than overwriting
        again = rice_bag(str(src), "--out", str(dst), "--target", stub.grpc, check=False)
        assert again.returncode != 0 and "exists" in again.stderr


@pytest.mark.slow
def test_bag_resumes_after_being_killed(tmp_path) -> None:
    work_s = 0.6
    srv = ServeProcess(["--workers-per-device", "1", "--weights", f"work_ms={work_s * 1000:.0f}"])
    try:
        fr = frames() + frames()  # four frames, work_s each
        src, dst = tmp_path / "in.bag", tmp_path / "out.bag"
        write_bag(src, "ros1", fr)
        part = tmp_path / "out.bag.rice-partial"
        cmd = [sys.executable, "-m", "service.cli", "bag", str(src), "--out", str(dst), "--target", srv.grpc,
               "--initial-topic", INITIAL, "--no-progress"]
        proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        try:
            assert wait_for(lambda: len(list(part.glob("frame-*.npz"))) >= 1, 60, 0.05)
        finally:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(10)
        done = sorted(p.name for p in part.glob("frame-*.npz"))
        assert 1 <= len(done) < 4 and not dst.exists()
        assert wait_for(lambda: metric(srv.url, "rice_workers_busy") == 0, 10)  # the killed run's last call ended
        before = metric(srv.url, "rice_requests_total", api="grpc")
        s = summary(rice_bag(str(src), "--out", str(dst), "--target", srv.grpc, "--initial-topic", INITIAL))
        assert s["resumed"] == len(done) and s["refined"] == 4 - len(done) and s["frames"] == 4, s
        # the frames done before were not sent again
        assert metric(srv.url, "rice_requests_total", api="grpc") - before == 4 - len(done)
        out = read_bag(dst)
        assert len(out["/rice/labels"]) == 4
        with GrpcClient(srv.grpc) as g:
            for k, f in enumerate(fr):
                want = g.refine(rgb=f["rgb"], depth=f["depth"], initial=f["initial"], intrinsics=f["intrinsics"],
                                depth_scale=0.001, seed=0, timeout_s=30)
                assert np.array_equal(C.labels_from_image(out["/rice/labels"][k][2]), want.labels), k
        # other settings do not mix with what a partial folder holds
        part.mkdir()
        (part / "config.json").write_text(json.dumps({"digest": "something else"}))
        p = rice_bag(str(src), "--out", str(tmp_path / "other.bag"), "--target", srv.grpc, "--limit", "1", check=False)
        assert p.returncode == 0  # another OUT, another partial folder
        p = rice_bag(str(src), "--out", str(dst), "--overwrite", "--target", srv.grpc, check=False)
        assert p.returncode != 0 and "--restart" in p.stderr
    finally:
        srv.close()


@pytest.mark.slow
def test_bag_engine_in_process_without_initial_equals_the_refiner(tmp_path) -> None:
    """ROS 2, no initial topic: the classical segmenter makes the initial segmentation, the engine refines it in
    the command's process; the labels are Refiner.refine's on the same inputs."""
    torch = pytest.importorskip("torch")
    from rice_engine import Frame, Intrinsics, Refiner, RefineParams
    from rice_engine.initial import segment

    f = frames()[0]
    src, dst = tmp_path / "in", tmp_path / "out"
    write_bag(src, "ros2", [f], initial=False)
    s = summary(rice_bag(str(src), "--out", str(dst), "--engine", "--device", "cpu", "--param", "iterations=1",
                         "--param", "branch=2", env={**os.environ, "OMP_NUM_THREADS": "1"}))
    assert s["frames"] == 1 and s["refined"] == 1 and s["mode"] == "engine", s
    frame = Frame(rgb=f["rgb"], depth=f["depth"].astype(np.float32) * np.float32(0.001),
                  intrinsics=Intrinsics(*f["intrinsics"]))
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        want = Refiner.load(device="cpu").refine(frame, segment(frame), params=RefineParams(seed=0, **SMALL))
    finally:
        torch.set_num_threads(old)
    got = read_bag(dst)["/rice/labels"][0][2]
    assert np.array_equal(C.labels_from_image(got), want.labels)
    assert want.labels.max() > 0

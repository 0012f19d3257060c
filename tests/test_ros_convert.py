"""rice_ros.convert and rice_ros.bridge without ROS: sensor_msgs <-> numpy, the objects JSON, the overlay, the
newest-frame mailbox; and that neither module imports ROS (what lets a ROS 2 adapter be one small file)."""

from __future__ import annotations

import ast
import json
import sys
import threading
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
ROS_PKG = REPO / "clients" / "ros"
sys.path.append(str(ROS_PKG))

from rice_ros import bridge as B  # noqa: E402
from rice_ros import convert as C  # noqa: E402

ROS_MODULES = {"rospy", "rclpy", "sensor_msgs", "std_msgs", "message_filters", "genpy", "roslib", "rosgraph",
               "rosbags", "cv_bridge"}


def msg(**fields) -> SimpleNamespace:
    return SimpleNamespace(**fields)


def img(a: np.ndarray, encoding: str, *, pad: int = 0, big: bool = False) -> SimpleNamespace:
    """A hand-made Image (not through image_fields): rows padded by ``pad`` bytes, optionally big-endian."""
    code, ch = C.ENCODINGS[encoding]
    dt = np.dtype(code).newbyteorder(">" if big else "<")
    h, w = a.shape[:2]
    rows = np.ascontiguousarray(a, dtype=dt).reshape(h, -1).view(np.uint8)
    data = np.concatenate([rows, np.full((h, pad), 0xAB, np.uint8)], axis=1).tobytes()
    return msg(height=h, width=w, encoding=encoding, is_bigendian=int(big), step=rows.shape[1] + pad, data=data)


@pytest.mark.parametrize("module", ["convert.py", "bridge.py"])
def test_ros_free_modules_import_no_ros(module: str) -> None:
    tree = ast.parse((ROS_PKG / "rice_ros" / module).read_text())
    names = {n.module.split(".")[0] for n in ast.walk(tree)
             if isinstance(n, ast.ImportFrom) and n.module and n.level == 0}
    names |= {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    assert not names & ROS_MODULES, names & ROS_MODULES
    assert "rospath" not in (ROS_PKG / "rice_ros" / module).read_text()


def test_rgb_encodings_padding_and_byte_order() -> None:
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (5, 7, 3), dtype=np.uint8)
    assert np.array_equal(C.rgb_from_image(img(rgb, "rgb8", pad=3)), rgb)
    assert np.array_equal(C.rgb_from_image(img(rgb[..., ::-1], "bgr8")), rgb)
    rgba = np.concatenate([rgb, np.full((5, 7, 1), 9, np.uint8)], axis=2)
    assert np.array_equal(C.rgb_from_image(img(rgba, "rgba8", pad=4)), rgb)
    assert np.array_equal(C.rgb_from_image(img(rgba[..., [2, 1, 0, 3]], "bgra8")), rgb)
    grey = rgb[..., 0]
    assert np.array_equal(C.rgb_from_image(img(grey, "mono8")), np.stack([grey] * 3, axis=2))
    with pytest.raises(C.ConversionError, match="8-bit"):
        C.rgb_from_image(img(grey.astype(np.uint16), "16UC1"))


def test_depth_millimetres_metres_and_invalid() -> None:
    mm = np.array([[0, 1, 1000], [65535, 512, 2]], dtype=np.uint16)
    for big, pad in ((False, 0), (True, 2)):
        d = C.depth_from_image(img(mm, "16UC1", big=big, pad=pad))
        assert d.dtype == np.float32 and np.array_equal(d, mm.astype(np.float32) * np.float32(0.001))
    assert np.array_equal(C.depth_from_image(img(mm, "mono16"), depth_scale=0.0001),
                          mm.astype(np.float32) * np.float32(0.0001))
    m = np.array([[0.5, np.nan, np.inf], [-1.0, 2.25, 0.0]], dtype=np.float32)
    d = C.depth_from_image(img(m, "32FC1", big=True))
    assert np.array_equal(d, np.array([[0.5, 0, 0], [0, 2.25, 0]], dtype=np.float32))
    with pytest.raises(C.ConversionError, match="16UC1"):
        C.depth_from_image(img(mm.astype(np.uint8), "mono8"))
    a, scale = C.depth_for_service(img(mm, "16UC1", big=True))
    assert a.dtype == np.uint16 and np.array_equal(a, mm) and scale == 0.001
    a, scale = C.depth_for_service(img(m, "32FC1"))
    assert a.dtype == np.float32 and scale is None and a[0, 0] == 0.5
    # what the node sends for 16UC1 (uint16 + scale) and for 32FC1 (metres) is the same depth
    f = C.depth_fields(np.array([[0.5, 1.234]], np.float32), "16UC1")
    assert C.image_to_array(msg(**f)).tolist() == [[500, 1234]]


def test_labels_and_round_trips() -> None:
    lab = np.array([[0, 3, 3], [700, 0, 65535]], dtype=np.uint16)
    for enc in ("16UC1", "mono16"):
        assert np.array_equal(C.labels_from_image(img(lab, enc, pad=2)), lab)
    f = C.labels_fields(lab)
    assert f["encoding"] == "16UC1" and f["step"] == 6 and f["is_bigendian"] == 0 and len(f["data"]) == 12
    assert np.array_equal(C.labels_from_image(msg(**f)), lab)
    assert np.array_equal(C.labels_from_image(img(lab.astype(np.int32), "32SC1")), lab)
    with pytest.raises(C.ConversionError, match="65535"):
        C.labels_from_image(img(np.array([[70000]], np.int32), "32SC1"))
    u = np.linspace(0, 1, 6, dtype=np.float32).reshape(2, 3)
    assert np.array_equal(C.image_to_array(msg(**C.uncertainty_fields(u))), u)
    with pytest.raises(C.ConversionError, match="integers"):
        C.image_fields(u, "16UC1")


def test_malformed_images_are_refused() -> None:
    good = img(np.zeros((4, 4), np.uint16), "16UC1")
    with pytest.raises(C.ConversionError, match="unsupported"):
        C.image_to_array(msg(**{**vars(good), "encoding": "yuv422"}))
    with pytest.raises(C.ConversionError, match="step"):
        C.image_to_array(msg(**{**vars(good), "step": 4}))
    with pytest.raises(C.ConversionError, match="data bytes"):
        C.image_to_array(msg(**{**vars(good), "data": good.data[:-1]}))
    with pytest.raises(C.ConversionError, match="empty"):
        C.image_to_array(msg(**{**vars(good), "height": 0}))


def test_camera_info_ros1_and_ros2_and_stamps() -> None:
    intr = (615.5, 616.25, 320.75, 239.5)
    ros1 = msg(**C.camera_info_fields(640, 480, intr))
    ros2 = msg(**C.camera_info_fields(640, 480, intr, ros2=True))
    assert C.intrinsics_from_camera_info(ros1) == intr == C.intrinsics_from_camera_info(ros2)
    with pytest.raises(C.ConversionError, match="K"):
        C.intrinsics_from_camera_info(msg(K=[0.0] * 9))
    h1 = msg(stamp=msg(secs=12, nsecs=500_000_000))
    h2 = msg(stamp=msg(sec=12, nanosec=500_000_000))
    assert C.stamp_seconds(h1) == C.stamp_seconds(h2) == 12.5
    assert C.stamp_pair(h1) == C.stamp_pair(h2) == (12, 500_000_000)


def test_objects_json_layout() -> None:
    objs = [{"id": 1, "area": np.int64(120), "bbox": (1, 2, 30, 40), "confidence": np.float32(0.5), "op": "split",
             "uncertain": True, "doubts": {"delete": 0.1, "split": 0.2, "merge": 0.3}}]
    doc = json.loads(C.objects_json(objs, stamp=(3, 4), frame_id="cam", num_objects=1, dropped=np.int64(2)))
    assert doc == {"stamp": {"sec": 3, "nanosec": 4}, "frame_id": "cam", "num_objects": 1, "dropped": 2,
                   "objects": [{"id": 1, "area": 120, "bbox": [1, 2, 30, 40], "confidence": 0.5, "uncertain": True,
                                "doubts": {"delete": 0.1, "split": 0.2, "merge": 0.3}, "op": "split"}]}


def test_overlay_tints_objects_outlines_and_flags() -> None:
    rgb = np.full((20, 30, 3), 100, np.uint8)
    lab = np.zeros((20, 30), np.uint16)
    lab[2:10, 2:12], lab[12:18, 15:28] = 1, 2
    out = C.overlay(rgb, lab)
    assert out.shape == rgb.shape and out.dtype == np.uint8
    assert np.array_equal(out[0, 0], rgb[0, 0]) and np.array_equal(out[19, 0], rgb[19, 0])  # background untouched
    assert not np.array_equal(out[5, 6], out[15, 20])  # two objects, two colours
    assert (out[C.boundaries(lab)] == 255).all()
    flagged = C.overlay(rgb, lab, uncertain_ids=[2])
    assert (flagged[C.boundaries(lab) & (lab == 2)] == (230, 30, 30)).all()
    unc = np.zeros((20, 30), np.float32)
    unc[5, 6] = 1.0
    assert C.overlay(rgb, lab, unc)[5, 6, 2] < out[5, 6, 2]  # high uncertainty drawn yellow (less blue)


def test_latest_slot_keeps_only_the_newest() -> None:
    s = B.LatestSlot()
    assert s.take(timeout=0) is None
    assert s.put(1) is False and s.put(2) is True and s.put(3) is True
    assert s.take(timeout=0) == 3 and s.take(timeout=0) is None
    got = []
    t = threading.Thread(target=lambda: got.append(s.take(timeout=5)))
    t.start()
    s.put("late")
    t.join(5)
    assert got == ["late"]


def test_settings_validate_tree_parameters() -> None:
    s = B.settings_from_params({"target": "h:1", "tree": {"iterations": 2, "max_nodes": 100}, "seed": "4",
                                "deadline_ms": 250})
    assert s.params == {"iterations": 2, "max_nodes": 100} and s.seed == 4 and s.deadline_ms == 250.0
    with pytest.raises(ValueError, match="unknown tree parameters"):
        B.settings_from_params({"tree": {"iterationz": 2}})
    with pytest.raises(ValueError, match="segmenter"):
        B.Settings(segmenter="magic")


def test_rosbags_messages_convert_like_rospy_ones() -> None:
    """The same functions read rosbags' ROS 1 and ROS 2 message objects (data as numpy arrays)."""
    pytest.importorskip("rosbags")
    from rosbags.typesys import Stores, get_typestore

    lab = np.arange(12, dtype=np.uint16).reshape(3, 4)
    for store in (Stores.ROS1_NOETIC, Stores.ROS2_HUMBLE):
        ts = get_typestore(store)
        T = ts.types
        hdr = (T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=5, nanosec=6), frame_id="f")
               if store == Stores.ROS2_HUMBLE else
               T["std_msgs/msg/Header"](seq=1, stamp=T["builtin_interfaces/msg/Time"](sec=5, nanosec=6), frame_id="f"))
        f = C.labels_fields(lab)
        m = T["sensor_msgs/msg/Image"](header=hdr, **{**f, "data": np.frombuffer(f["data"], np.uint8)})
        raw = ts.serialize_cdr(m, m.__msgtype__) if store == Stores.ROS2_HUMBLE else \
            ts.serialize_ros1(m, m.__msgtype__)
        back = (ts.deserialize_cdr if store == Stores.ROS2_HUMBLE else ts.deserialize_ros1)(raw, m.__msgtype__)
        assert np.array_equal(C.labels_from_image(back), lab) and C.stamp_pair(back.header) == (5, 6)

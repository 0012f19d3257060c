"""The ROS 1 node: camera topics in, refined segmentation out, through the RICE service over gRPC.

    python -m rice_ros.node [ROS remappings and _params]      # or: rosrun / roslaunch rice_ros ...

Subscribes (relative names, remap them onto the camera's topics; launch/refiner.launch does RealSense's):

- ``rgb`` (sensor_msgs/Image: rgb8, bgr8, rgba8, bgra8, mono8)
- ``depth`` (sensor_msgs/Image: 16UC1 millimetres, or ``~depth_scale`` metres per unit; 32FC1 metres),
  registered to the RGB image (RealSense: ``aligned_depth_to_color``)
- ``camera_info`` (sensor_msgs/CameraInfo of the RGB image)
- ``initial`` (sensor_msgs/Image: 16UC1/mono16 instance ids), only with ``~use_initial``; without it the
  bundled classical segmenter makes the initial segmentation (``~segmenter``)

synchronised by stamp (message_filters; ``~sync``: approximate within ``~slop`` s, or exact). Publishes, with
the header of the RGB image: ``~labels`` (16UC1, 0 = background, ids 1..N), ``~uncertainty`` (32FC1 in
[0, 1]), ``~overlay`` (rgb8, for rviz), ``~objects`` (std_msgs/String, JSON: docs/ros.md), and ``~stats``
(std_msgs/String, JSON: received, refined, dropped, failed, retries, latency_s, lag_s, once a second).
Serves ``~refine_frame`` (rice_ros/RefineFrame): one given frame, answered synchronously.

Parameters (private): ``~target`` (host:port of the gRPC API, 127.0.0.1:50051), ``~api_key``, ``~tls``,
``~deadline_ms`` (5000), ``~seed`` (0), ``~tree`` (a dict of tree / budget parameters: iterations, branch,
perturbations, threshold, ops, min_size, use_sgs, margin, …, max_nodes, max_edges), ``~use_initial``
(false), ``~segmenter`` (auto | local | service), ``~depth_scale``, ``~sync`` (approximate), ``~slop``
(0.05), ``~queue_size`` (5), ``~retry_max_s`` (5), ``~publish_overlay`` (true).
"""

from __future__ import annotations

import json
import sys
import time
from typing import Any, Optional

from .rospath import ensure_ros

ensure_ros()

import message_filters  # noqa: E402
import rospy  # noqa: E402
from sensor_msgs.msg import CameraInfo, Image  # noqa: E402
from std_msgs.msg import String  # noqa: E402

from . import convert as C  # noqa: E402
from .bridge import Bridge, FrameIn, settings_from_params  # noqa: E402
from .srv import RefineFrame, RefineFrameResponse  # noqa: E402

PARAMS = ("target", "api_key", "tls", "deadline_ms", "timeout_margin_s", "seed", "tree", "segmenter", "retry_min_s",
          "retry_max_s", "log_every_s")


class _RosLog:
    """logging.Logger's calls onto rospy's."""

    @staticmethod
    def info(msg: str, *a: Any) -> None:
        rospy.loginfo(msg, *a)

    @staticmethod
    def warning(msg: str, *a: Any) -> None:
        rospy.logwarn(msg, *a)

    @staticmethod
    def error(msg: str, *a: Any) -> None:
        rospy.logerr(msg, *a)

    @staticmethod
    def exception(msg: str, *a: Any) -> None:
        import traceback

        rospy.logerr((msg % a if a else msg) + "\n" + traceback.format_exc())


class RefinerNode:
    def __init__(self) -> None:
        p = {k: rospy.get_param("~" + k) for k in PARAMS if rospy.has_param("~" + k)}
        self.settings = settings_from_params(p)
        self.use_initial = bool(rospy.get_param("~use_initial", False))
        ds = rospy.get_param("~depth_scale", None)
        self.depth_scale = float(ds) if ds not in (None, "") else None
        self.publish_overlay = bool(rospy.get_param("~publish_overlay", True))
        self.bridge = Bridge(self.settings, self._publish, log=_RosLog(), now=lambda: rospy.get_time())

        self.pub_labels = rospy.Publisher("~labels", Image, queue_size=2)
        self.pub_unc = rospy.Publisher("~uncertainty", Image, queue_size=2)
        self.pub_overlay = rospy.Publisher("~overlay", Image, queue_size=2)
        self.pub_objects = rospy.Publisher("~objects", String, queue_size=2)
        self.pub_stats = rospy.Publisher("~stats", String, queue_size=2, latch=True)

        qs = int(rospy.get_param("~queue_size", 5))
        subs = [message_filters.Subscriber("rgb", Image, queue_size=qs, buff_size=1 << 24),
                message_filters.Subscriber("depth", Image, queue_size=qs, buff_size=1 << 24),
                message_filters.Subscriber("camera_info", CameraInfo, queue_size=qs)]
        if self.use_initial:
            subs.append(message_filters.Subscriber("initial", Image, queue_size=qs, buff_size=1 << 24))
        if rospy.get_param("~sync", "approximate") == "exact":
            self.sync = message_filters.TimeSynchronizer(subs, qs)
        else:
            self.sync = message_filters.ApproximateTimeSynchronizer(subs, qs, float(rospy.get_param("~slop", 0.05)))
        self.sync.registerCallback(self._frame)
        self.service = rospy.Service("~refine_frame", RefineFrame, self._serve)
        self._stats_timer = rospy.Timer(rospy.Duration(1.0), lambda _e: self._publish_stats())
        self.bridge.start()
        seg = "the initial topic" if self.use_initial else f"initial from segmenter={self.bridge.segmenter}"
        if not self.use_initial and self.bridge.segmenter == "service":
            rospy.logwarn("rice_ros: no initial topic (~use_initial) and no local segmenter (rice_engine) here: frames "
                          "go without an initial segmentation, which servers that require one refuse")
        rospy.loginfo("rice_ros: refining %s, %s, %s via %s (deadline %.0f ms, tree %s)",
                      rospy.resolve_name("rgb"), rospy.resolve_name("depth"), seg, self.settings.target,
                      self.settings.deadline_ms, self.settings.params or "the service's defaults")

    # ------------------------------------------------------------------ in
    def _convert(self, rgb: Image, depth: Image, info: CameraInfo, initial: Optional[Image]) -> FrameIn:
        depth_arr, scale = C.depth_for_service(depth, self.depth_scale)
        ini = C.labels_from_image(initial) if initial is not None and initial.height > 0 else None
        return FrameIn(rgb=C.rgb_from_image(rgb), depth=depth_arr, intrinsics=C.intrinsics_from_camera_info(info),
                       initial=ini, depth_scale=scale, header=rgb.header, stamp_s=C.stamp_seconds(rgb.header))

    def _frame(self, rgb: Image, depth: Image, info: CameraInfo, initial: Optional[Image] = None) -> None:
        try:
            f = self._convert(rgb, depth, info, initial)
        except (C.ConversionError, ValueError) as e:
            rospy.logerr_throttle(10.0, f"rice_ros: frame at {rgb.header.stamp.to_sec():.3f} ignored: {e}")
            return
        self.bridge.submit(f)

    # ------------------------------------------------------------------ out
    def _messages(self, f: FrameIn, out: Any, info: dict) -> tuple[Image, Image, Optional[Image], String]:
        hdr = f.header
        labels = Image(header=hdr, **C.labels_fields(out.labels))
        unc = Image(header=hdr, **C.uncertainty_fields(out.uncertainty)) if out.uncertainty is not None else None
        ov = None
        if self.publish_overlay:
            ov = Image(header=hdr, **C.rgb_fields(C.overlay(f.rgb, out.labels, out.uncertainty,
                                                             uncertain_ids=[o["id"] for o in out.objects
                                                                            if o.get("uncertain")])))
        doc = C.objects_json(out.objects, stamp=C.stamp_pair(hdr), frame_id=hdr.frame_id,
                             seq=int(getattr(hdr, "seq", 0)), request_id=out.request_id,
                             num_objects=out.num_objects, score=out.score, partial=out.partial,
                             model_version=out.model_version, stats=out.stats, **info)
        return labels, unc, ov, String(data=doc)

    def _publish(self, f: FrameIn, out: Any, info: dict) -> None:
        labels, unc, ov, objs = self._messages(f, out, info)
        self.pub_labels.publish(labels)
        if unc is not None:
            self.pub_unc.publish(unc)
        if ov is not None:
            self.pub_overlay.publish(ov)
        self.pub_objects.publish(objs)

    def _publish_stats(self) -> None:
        s = self.bridge.stats()
        self.pub_stats.publish(String(data=json.dumps(s, default=str)))
        if s["dropped"] or s["failed"] or s["retries"]:
            rospy.loginfo_throttle(30.0, "rice_ros: %d frames received, %d refined, %d dropped (newer frame came), "
                                   "%d failed, %d retries; last latency %s s, lag %s s" % (
                                       s["received"], s["refined"], s["dropped"], s["failed"], s["retries"],
                                       _fmt(s["latency_s"]), _fmt(s["lag_s"])))

    # ------------------------------------------------------------------ the service
    def _serve(self, req: Any) -> Any:
        try:
            f = self._convert(req.rgb, req.depth, req.camera_info, req.initial)
        except (C.ConversionError, ValueError) as e:
            return RefineFrameResponse(error=f"bad input: {e}")
        t0 = time.monotonic()
        try:
            out = self.bridge.refine(f)
        except Exception as e:  # noqa: BLE001 - answered, never raised into rospy
            return RefineFrameResponse(error=f"{type(e).__name__}: {getattr(e, 'message', e)}")
        labels, unc, ov, objs = self._messages(f, out, {"latency_s": time.monotonic() - t0})
        return RefineFrameResponse(labels=labels, uncertainty=unc or Image(), overlay=ov or Image(),
                                   objects=objs.data, partial=bool(out.partial), error="")

    def shutdown(self) -> None:
        self._stats_timer.shutdown()
        self.bridge.stop()


def _fmt(v: Optional[float]) -> str:
    return "-" if v is None else f"{v:.3f}"


def main(argv: Optional[list[str]] = None) -> int:
    rospy.init_node("rice_refiner", argv=argv if argv is not None else sys.argv)
    try:
        node = RefinerNode()
    except (ValueError, RuntimeError) as e:
        rospy.logfatal(f"rice_ros: {e}")
        return 2
    rospy.on_shutdown(node.shutdown)
    rospy.spin()
    return 0


if __name__ == "__main__":
    sys.exit(main())

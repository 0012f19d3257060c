"""Find the ROS 1 Python packages (rospy, message_filters, sensor_msgs, ...) from this interpreter.

When ``import rospy`` fails, the ROS packages of the directory where Debian (``python3-rospy``:
/usr/lib/python3/dist-packages) or a ROS Noetic install (/opt/ros/noetic/lib/python3/dist-packages) keeps them
are made importable — and only those: a directory of links to rospy, rosgraph, roslib, rospkg, genpy, genmsg,
message_filters, catkin_pkg, the ``*_msgs`` / ``*_srvs`` packages and the few they import is *appended* to
``sys.path``. So this environment's own packages (numpy, grpcio, protobuf of rice-client, …) stay first, and
nothing else of the system's site-packages (an old cryptography, PyYAML, …) leaks into it. A sourced ROS
environment (``PYTHONPATH``) needs nothing. ``RICE_ROS_PYTHONPATH`` (``:``-separated) names more directories
to look in first.
"""

from __future__ import annotations

import hashlib
import os
import sys
import tempfile
from pathlib import Path

CANDIDATES = ("/opt/ros/noetic/lib/python3/dist-packages", "/usr/lib/python3/dist-packages")
# what rospy, message_filters, the message packages and genpy import from a ROS / Debian site-packages
ROS_PACKAGES = ("rospy", "rosgraph", "roslib", "rospkg", "genpy", "genmsg", "message_filters", "roscpp", "catkin",
                "catkin_pkg", "rostopic", "rosservice", "rosbag", "roslz4", "netifaces", "pyparsing")


def _wanted(name: str) -> bool:
    base = name.split(".", 1)[0]
    return base in ROS_PACKAGES or base.endswith(("_msgs", "_srvs"))


def ros_only_view(site: Path) -> Path:
    """A directory of links to the ROS packages of ``site`` (created once per site and user)."""
    tag = hashlib.sha256(str(site.resolve()).encode()).hexdigest()[:12]
    view = Path(tempfile.gettempdir()) / f"rice_ros_path_{os.getuid()}_{tag}"
    view.mkdir(parents=True, exist_ok=True)
    for entry in site.iterdir():
        if entry.name.endswith((".dist-info", ".egg-info", ".pth")) or not _wanted(entry.name):
            continue
        if not (entry.is_dir() or entry.suffix in (".py", ".so")):
            continue
        link = view / entry.name
        if not link.exists():
            try:
                link.symlink_to(entry)
            except FileExistsError:  # another process made it meanwhile
                pass
    return view


def ensure_ros() -> None:
    """Make ``import rospy`` work or raise ImportError saying what to install."""
    try:
        import rospy  # noqa: F401

        return
    except ImportError:
        pass
    extra = [p for p in os.environ.get("RICE_ROS_PYTHONPATH", "").split(":") if p]
    for d in (*extra, *CANDIDATES):
        if (Path(d) / "rospy").is_dir():
            view = str(ros_only_view(Path(d)))
            if view not in sys.path:
                sys.path.append(view)
            break
    try:
        import rospy  # noqa: F401,F811
    except ImportError as e:
        raise ImportError(f"rospy not found ({e}): install ROS 1's Python packages (Debian: apt-get install "
                          "python3-rospy python3-sensor-msgs python3-message-filters python3-rosmaster), or source "
                          "your ROS environment") from None

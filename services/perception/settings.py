"""Settings of `hgcr perception`: CLI flags over HGCR_* environment variables over a --config file."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field

from common.settings import Settings
from common.tasks import TaskName
from common.workers import default_worker


class PerceptionSettings(Settings):
    run: str = "default"
    worker: str = Field(default_factory=lambda: default_worker(),
                        description="Worker id of this perception service (its liveliness token and metrics).")
    task: TaskName = "diagonal-fold"
    camera: str = Field("top", description="Camera id: perception/<camera>/state (and camera/<camera>/… for "
                        "the bus source).")
    source: Literal["bus", "realsense", "video", "mcap"] = Field(
        "bus", description="bus: camera/<camera>/{color,depth,info} (the sim driver, another host's camera); "
        "realsense: a D435i through pyrealsense2; video: an OpenCV VideoCapture device or file; mcap: a log.")
    device: str = Field("", description="video: device index or file; realsense: serial (empty: the first); "
                        "mcap: the log file.")
    camera_pose: Path | None = Field(None, description="T_base_cam file from `hgcr calibrate` (needed by every "
                                     "source but bus, whose camera_info carries the pose).")
    intrinsics: Path | None = Field(None, description="video source: JSON with K (3×3) and D (distortion).")
    table_depth: float = Field(0.0, description="video source (no depth): distance camera → table along the "
                               "optical axis (m), used as every pixel's depth.")
    robot: str = Field("ur5e", description="The robot whose commands and results this camera watches (the "
                       "grasped point takes the placement point after a place).")
    retry_s: float = Field(2.0, description="Seconds between attempts to reopen a camera that went away.")
    publish_hz: float = Field(2.0, ge=0.0, description="A camera this service reads itself (every source but "
                              "bus): its frames on camera/<camera>/{color,depth,info} at most this often, for "
                              "the demo and live pages (0: none).")

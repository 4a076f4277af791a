"""The project's messages as Foxglove's well-known schemas (protobuf classes of
``foxglove-schemas-protobuf``). Pure functions, no I/O.

Every ``timestamp`` is the message's simulation time ``t`` (s since the
trial's reset), clamped to 0..:data:`MAX_T_S` (a payload may carry any
finite number; the raw channel keeps it exactly). Image coordinates are the
frame's pixels, origin top-left, as the experts' boxes are.
"""
from __future__ import annotations

import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.CylinderPrimitive_pb2 import CylinderPrimitive
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from foxglove_schemas_protobuf.Point2_pb2 import Point2
from foxglove_schemas_protobuf.PointsAnnotation_pb2 import PointsAnnotation
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.TextAnnotation_pb2 import TextAnnotation
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf.timestamp_pb2 import Timestamp
from scipy.spatial.transform import Rotation

from common.messages import Detections, Frame, Target, VehicleState
from common.geometry import rotation_world_body

MAX_T_S = 1e9  # largest simulation time shown as a timestamp, s
WORLD, VEHICLE, CAMERA = "world", "vehicle", "camera"  # frame ids
# Colours (RGBA, 0..1): one per expert, the fused target white.
EXPERT_RGBA = {"far": (1.0, 0.55, 0.0, 1.0), "near": (0.0, 0.8, 1.0, 1.0)}
OTHER_RGBA = (0.8, 0.8, 0.8, 1.0)
TARGET_RGBA = (1.0, 1.0, 1.0, 1.0)
PAD_RGBA = (0.1, 0.9, 0.2, 0.6)
BOX_THICKNESS_PX = 2.0
BEST_THICKNESS_PX = 3.0
CHOSEN_THICKNESS_PX = 5.0
FONT_PX = 12.0


def stamp(t: float) -> Timestamp:
    ts = Timestamp()
    ts.FromNanoseconds(int(round(min(max(t, 0.0), MAX_T_S) * 1e9)))
    return ts


def _color(rgba) -> Color:
    return Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])


def image(frame: Frame, fmt: str = "jpeg", jpeg_quality: int = 90) -> CompressedImage | RawImage:
    """A JPEG frame as it came; an rgb8 frame JPEG-encoded (``fmt`` jpeg) or as it is (raw)."""
    if frame.encoding == "jpeg":
        return CompressedImage(timestamp=stamp(frame.t), frame_id=CAMERA, format="jpeg", data=frame.data)
    if fmt == "raw":
        return RawImage(timestamp=stamp(frame.t), frame_id=CAMERA, width=frame.width, height=frame.height,
                        encoding="rgb8", step=3 * frame.width, data=frame.data)
    import cv2

    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(frame.image()[..., ::-1]),
                           [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
    if not ok:
        raise ValueError(f"could not JPEG-encode a {frame.width}x{frame.height} frame")
    return CompressedImage(timestamp=stamp(frame.t), frame_id=CAMERA, format="jpeg", data=buf.tobytes())


def calibration(frame: Frame) -> CameraCalibration:
    """The pinhole intrinsics the frame carries (no distortion: the sim's camera is ideal)."""
    fx, fy, cx, cy = frame.fx, frame.fy, frame.cx, frame.cy
    return CameraCalibration(timestamp=stamp(frame.t), frame_id=CAMERA, width=frame.width, height=frame.height,
                             distortion_model="plumb_bob", D=[0.0] * 5, K=[fx, 0, cx, 0, fy, cy, 0, 0, 1],
                             R=[1, 0, 0, 0, 1, 0, 0, 0, 1], P=[fx, 0, cx, 0, 0, fy, cy, 0, 0, 0, 1, 0])


def l1_to_centre(u: float, v: float, width: float, height: float) -> float:
    """The paper's D_k of a box centre (u, v) in a width x height frame, px."""
    return abs(u - width / 2) + abs(v - height / 2)


def _box_loop(u, v, w, h, t, rgba, thickness, fill=None) -> PointsAnnotation:
    corners = [(u - w / 2, v - h / 2), (u + w / 2, v - h / 2), (u + w / 2, v + h / 2), (u - w / 2, v + h / 2)]
    return PointsAnnotation(timestamp=stamp(t), type=PointsAnnotation.LINE_LOOP,
                            points=[Point2(x=x, y=y) for x, y in corners], outline_color=_color(rgba),
                            fill_color=_color(fill or (0, 0, 0, 0)), thickness=thickness)


def _text(x, y, t, text, rgba) -> TextAnnotation:
    return TextAnnotation(timestamp=stamp(t), position=Point2(x=x, y=y), text=text, font_size=FONT_PX,
                          text_color=_color(rgba), background_color=_color((0, 0, 0, 0.6)))


def expert_annotations(det: Detections, width: int, height: int) -> ImageAnnotations:
    """One outline per box in the expert's colour (its best box thicker), each
    labelled with its confidence; the best one also with its D_k."""
    rgba = EXPERT_RGBA.get(det.expert, OTHER_RGBA)
    best = det.best()
    out = ImageAnnotations()
    for row in det.boxes:
        u, v, w, h, conf = row
        is_best = row is best
        out.points.append(_box_loop(u, v, w, h, det.t, rgba, BEST_THICKNESS_PX if is_best else BOX_THICKNESS_PX))
        label = f"{det.expert} {conf:.2f}"
        if is_best:
            label += f" D={l1_to_centre(u, v, width, height):.0f}px"
        out.texts.append(_text(u - w / 2, v - h / 2 - FONT_PX, det.t, label, rgba))
    return out


def target_annotations(tg: Target) -> ImageAnnotations:
    """The chosen raw box highlighted (thick, filled, the chosen expert's
    colour), the smoothed box white, and a line naming the choice and each D_k."""
    out = ImageAnnotations()
    dists = " ".join(f"D_{e}={d:.0f}" for e, d in sorted(tg.distances_px.items()))
    if not tg.valid:
        out.texts.append(_text(4, 4, tg.t, f"no target {dists}".strip(), TARGET_RGBA))
        return out
    rgba = EXPERT_RGBA.get(tg.expert, OTHER_RGBA)
    if len(tg.raw_box) == 4:
        out.points.append(_box_loop(*tg.raw_box, tg.t, rgba, CHOSEN_THICKNESS_PX, fill=(*rgba[:3], 0.2)))
    out.points.append(_box_loop(*tg.box, tg.t, TARGET_RGBA, BOX_THICKNESS_PX))
    out.texts.append(_text(4, 4, tg.t, f"chosen {tg.expert} {tg.conf:.2f} {dists}", rgba))
    return out


def quaternion(roll: float, pitch: float, yaw: float) -> Quaternion:
    """The vehicle's attitude (the sim camera's ``R_world_body``) as a quaternion."""
    x, y, z, w = Rotation.from_matrix(rotation_world_body(roll, pitch, yaw)).as_quat()
    return Quaternion(x=x, y=y, z=z, w=w)


def vehicle_transform(st: VehicleState) -> FrameTransform:
    return FrameTransform(timestamp=stamp(st.t), parent_frame_id=WORLD, child_frame_id=VEHICLE,
                          translation=Vector3(x=st.x, y=st.y, z=st.z), rotation=quaternion(st.roll, st.pitch, st.yaw))


def vehicle_pose(st: VehicleState) -> PoseInFrame:
    return PoseInFrame(timestamp=stamp(st.t), frame_id=WORLD,
                       pose=Pose(position=Vector3(x=st.x, y=st.y, z=st.z),
                                 orientation=quaternion(st.roll, st.pitch, st.yaw)))


def pad_scene(x: float, y: float, z: float, size: float, t: float = 0.0) -> SceneUpdate:
    """The helipad as a flat disc in the world frame (centre x, y on a roof at z; size = diameter, m)."""
    disc = CylinderPrimitive(pose=Pose(position=Vector3(x=x, y=y, z=z + 0.05), orientation=Quaternion(w=1.0)),
                             size=Vector3(x=size, y=size, z=0.1), bottom_scale=1.0, top_scale=1.0,
                             color=_color(PAD_RGBA))
    return SceneUpdate(entities=[SceneEntity(timestamp=stamp(t), frame_id=WORLD, id="helipad", cylinders=[disc])])

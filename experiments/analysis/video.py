"""MP4 of one landing trial in the style of the paper's Fig. 1.

:func:`write_video` lays the recorded camera frames of one start side by
side: the dual run first, then the near-only and far-only runs of the same
start when they were recorded. Each panel draws that run's detections and
fusion output on its own frame:

=============  ==========  ==========================================
item           colour      what
=============  ==========  ==========================================
near boxes     green       every box of the near expert, with its conf
far boxes      orange      every box of the far expert, with its conf
raw box        yellow      the box the gate chose this frame
smoothed box   magenta     the box the controller steered on
cross          white       the camera centre, the gate's reference
=============  ==========  ==========================================

with a header (model, trial) and a footer (frame, sim time, altitude AGL,
controller phase, chosen expert, legend). Input per run is a
``frames/<model>/<trial>/`` directory: ``000000.jpg``, ``000001.jpg``, ...
(BGR JPEG) and ``meta.jsonl``, one JSON object per frame (``seq``, ``t``,
``agl``, ``z``, ``phase``, ``far``/``near`` as ``[[u, v, w, h, conf], ...]``,
``expert``, ``raw_box``/``box`` as ``[u, v, w, h]`` or ``[]``; centre and size
in frame pixels). Runs of different length are aligned by frame index and
the shorter ones hold their last frame; a missing or unreadable JPEG shows
the run's previous frame (or a blank one) with a note, never an error.
"""
from __future__ import annotations

import json
import logging
import math
from pathlib import Path
from services.fusion.core import MODES

import cv2
import numpy as np

log = logging.getLogger("video")

PANEL_PX = 448  # side of one camera panel, px (the camera's frame size)
HEADER_PX = 28  # title bar above each panel, px
FOOTER_PX = 56  # text bar below each panel, px
ORDER = MODES  # panel order, as in the paper's comparison
# BGR colours of the overlays (see the module docstring's table).
NEAR_BGR = (0, 200, 0)
FAR_BGR = (0, 140, 255)
RAW_BGR = (0, 255, 255)
SMOOTH_BGR = (255, 0, 255)
TEXT_BGR = (255, 255, 255)
BAR_BGR = (32, 32, 32)
FONT = cv2.FONT_HERSHEY_SIMPLEX


# -- reading a run ---------------------------------------------------------------------


def read_meta(run_dir: Path) -> list[dict]:
    """Frame records of ``meta.jsonl``; bad lines are logged and kept as empty records (frames stay aligned)."""
    path = run_dir / "meta.jsonl"
    if not path.is_file():
        return []
    meta = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            log.warning("%s:%d: not JSON, frame drawn without overlays", path, n)
            rec = {}
        meta.append(rec if isinstance(rec, dict) else {})
    return meta


def frame_count(run_dir: Path, meta: list[dict]) -> int:
    """Frames of a run: its meta lines, or its JPEGs when there is no meta."""
    return len(meta) if meta else len(list(run_dir.glob("*.jpg")))


def jpeg_path(run_dir: Path, index: int, rec: dict) -> Path:
    """The JPEG of frame ``index``: named by position, else by the record's ``seq``."""
    path = run_dir / f"{index:06d}.jpg"
    seq = rec.get("seq")
    if not path.is_file() and isinstance(seq, int):
        path = run_dir / f"{seq:06d}.jpg"
    return path


def read_frame(path: Path) -> tuple[np.ndarray | None, float]:
    """The JPEG as a PANEL_PX square BGR image (None if missing or unreadable), and the
    factor from its pixels to the panel's, which the boxes (in frame pixels) are scaled by."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR) if path.is_file() else None
    if img is None:
        return None, 1.0
    scale = PANEL_PX / img.shape[1]
    if img.shape[:2] != (PANEL_PX, PANEL_PX):
        img = cv2.resize(img, (PANEL_PX, PANEL_PX), interpolation=cv2.INTER_AREA)
    return img, scale


# -- drawing -----------------------------------------------------------------------------


def _box(v) -> list[float] | None:
    """``[u, v, w, h(, conf)]`` as floats if finite and of positive size, else None."""
    try:
        b = [float(x) for x in v]
    except (TypeError, ValueError):
        return None
    if len(b) < 4 or not all(math.isfinite(x) for x in b) or b[2] <= 0 or b[3] <= 0:
        return None
    return b


def draw_box(img: np.ndarray, box, colour, thickness: int, scale: float, label: str = "") -> None:
    """Centre/size box ``[u, v, w, h]`` in source pixels, scaled by ``scale`` onto the panel."""
    b = _box(box)
    if b is None:
        return
    u, v, w, h = (x * scale for x in b[:4])
    p1, p2 = (int(round(u - w / 2)), int(round(v - h / 2))), (int(round(u + w / 2)), int(round(v + h / 2)))
    cv2.rectangle(img, p1, p2, colour, thickness, cv2.LINE_AA)
    if label:
        cv2.putText(img, label, (p1[0], max(10, p1[1] - 3)), FONT, 0.38, colour, 1, cv2.LINE_AA)


def draw_overlays(img: np.ndarray, rec: dict, scale: float) -> None:
    """Both experts' boxes, the chosen raw box, the smoothed box and the camera centre."""
    for key, colour in (("far", FAR_BGR), ("near", NEAR_BGR)):
        for b in rec.get(key) or []:
            conf = b[4] if isinstance(b, (list, tuple)) and len(b) > 4 else None
            label = f"{key} {conf:.2f}" if isinstance(conf, (int, float)) else key
            draw_box(img, b, colour, 1, scale, label)
    # Smoothed thick first, raw thin on top: both stay visible when smoothing has converged onto the raw box.
    draw_box(img, rec.get("box"), SMOOTH_BGR, 3, scale)
    draw_box(img, rec.get("raw_box"), RAW_BGR, 1, scale)
    c = PANEL_PX // 2
    cv2.drawMarker(img, (c, c), TEXT_BGR, cv2.MARKER_CROSS, 14, 1, cv2.LINE_AA)


def _num_text(v, unit: str) -> str:
    return f"{v:.1f} {unit}" if isinstance(v, (int, float)) and math.isfinite(v) else "?"


def draw_footer(bar: np.ndarray, index: int, rec: dict, note: str) -> None:
    """Frame, time, altitude, phase and chosen expert on line 1; the colour legend on line 2."""
    line = (f"#{index}  t {_num_text(rec.get('t'), 's')}  agl {_num_text(rec.get('agl'), 'm')}  "
            f"{rec.get('phase') or '-'}  expert {rec.get('expert') or '-'}")
    cv2.putText(bar, line, (6, 20), FONT, 0.45, TEXT_BGR, 1, cv2.LINE_AA)
    x = 6
    for name, colour in (("near", NEAR_BGR), ("far", FAR_BGR), ("raw", RAW_BGR), ("smoothed", SMOOTH_BGR)):
        cv2.rectangle(bar, (x, 34), (x + 12, 46), colour, -1)
        cv2.putText(bar, name, (x + 16, 45), FONT, 0.42, TEXT_BGR, 1, cv2.LINE_AA)
        x += 24 + 9 * len(name)
    if note:
        cv2.putText(bar, note, (x + 4, 45), FONT, 0.42, (80, 80, 255), 1, cv2.LINE_AA)


class RunPanel:
    """One run's frames, drawn one index at a time; past its end it holds its last frame."""

    def __init__(self, model: str, run_dir: Path):
        self.model, self.dir = model, Path(run_dir)
        self.meta = read_meta(self.dir)
        self.n = frame_count(self.dir, self.meta)
        self.trial = self.dir.name
        self.last: np.ndarray | None = None  # last camera image read, kept for missing JPEGs
        self.scale = 1.0  # frame pixels -> panel pixels of the last image read
        if not self.dir.is_dir():
            log.warning("%s: no frame directory %s", model, self.dir)

    def render(self, index: int) -> np.ndarray:
        """Panel (header, camera view with overlays, footer) for output frame ``index``."""
        i = min(index, self.n - 1) if self.n else 0
        rec = self.meta[i] if i < len(self.meta) else {}
        img, scale = read_frame(jpeg_path(self.dir, i, rec)) if self.n else (None, 1.0)
        note = ""
        if img is None:
            note = "frame missing"
            img = self.last.copy() if self.last is not None else np.zeros((PANEL_PX, PANEL_PX, 3), np.uint8)
        else:
            self.last, self.scale = img.copy(), scale
        draw_overlays(img, rec, scale=self.scale)
        header = np.full((HEADER_PX, PANEL_PX, 3), BAR_BGR, np.uint8)
        held = "  (ended)" if index >= self.n else ""
        cv2.putText(header, f"{self.model}  {self.trial}{held}", (6, 19), FONT, 0.55, TEXT_BGR, 1, cv2.LINE_AA)
        footer = np.full((FOOTER_PX, PANEL_PX, 3), BAR_BGR, np.uint8)
        draw_footer(footer, i, rec, note)
        return np.vstack([header, img, footer])


def panel_order(runs: dict) -> list[str]:
    """dual, near, far first (those present), then any other runs in the order given."""
    return [m for m in ORDER if m in runs] + [m for m in runs if m not in ORDER]


def write_video(path_mp4: str | Path, runs: dict[str, Path], fps: float = 10) -> Path:
    """Write the side-by-side MP4 (codec mp4v) of ``runs`` (model -> frames dir); returns its path.

    Frames: as many as the longest run. Raises ValueError if no run has a
    frame, RuntimeError if OpenCV cannot open a writer for the file.
    """
    panels = [RunPanel(m, Path(runs[m])) for m in panel_order(runs)]
    n = max((p.n for p in panels), default=0)
    if n == 0:
        raise ValueError(f"no frames in any run: {dict(runs)}")
    path = Path(path_mp4)
    path.parent.mkdir(parents=True, exist_ok=True)
    size = (PANEL_PX * len(panels), HEADER_PX + PANEL_PX + FOOTER_PX)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), size)
    if not writer.isOpened():
        raise RuntimeError(f"cv2.VideoWriter cannot write {path} with mp4v")
    try:
        for i in range(n):
            writer.write(np.hstack([p.render(i) for p in panels]))
    finally:
        writer.release()
    log.info("wrote %s: %d frames of %s at %g fps", path, n, "+".join(p.model for p in panels), fps)
    return path

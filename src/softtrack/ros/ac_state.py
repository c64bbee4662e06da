"""The surgeon's active-constraint definition, kept on disk so that a restarted tracker node
restores it (no ROS import: the tracker node adds the ROS side, pytest tests this directly).

A definition is the polygon, the image size and the frame it was drawn on.  It is written as two
files in the node's state directory: ``<name>-<token>.png`` (the frame, lossless) and
``<name>.json`` (polygon, size, the PNG's file name and SHA-256, the ROS session it was made in).
Each file is written to a temporary name, fsynced and renamed, the JSON last, then the directory is
fsynced: a crash leaves either the old definition or the new one, never a mix, and once ``save``
has returned the new one survives even a power cut.  The JSON names its frame by a bare file
name of that one pattern, so not even an edited state file can make the node read another file.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Tuple

import numpy as np

from softtrack.geometry import PolygonError, validate_polygon

STATE_VERSION = 1
#: a stored polygon on a frame of another size is rescaled only when the aspect ratio is the same
ASPECT_TOLERANCE = 0.01


class StateError(ValueError):
    """The state file cannot be used (unreadable, corrupt, inconsistent); the message says why."""


@dataclass
class SavedConstraint:
    polygon: np.ndarray  #: (N, 2), pixels of ``frame``
    frame: np.ndarray  #: BGR, the frame the polygon was drawn on
    session: str  #: the ROS session (the master's /run_id) it was defined in
    saved_at: float  #: wall clock (s since the epoch)
    source: str  #: "service", "initial_polygon", ...

    @property
    def size(self) -> Tuple[int, int]:
        return self.frame.shape[1], self.frame.shape[0]


def _write_atomic(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


class ConstraintStore:
    """The state files of one tracker node (``name``: its node name, made file-safe)."""

    def __init__(self, directory, name: str, max_vertices: int = 1000):
        self.directory = Path(os.path.expanduser(str(directory)))
        self.name = re.sub(r"[^A-Za-z0-9_]+", "_", name).strip("_") or "softtrack"
        self.max_vertices = max_vertices
        self._frame_pattern = re.compile(re.escape(self.name) + r"-[0-9a-f]{16}\.png")

    @property
    def json_path(self) -> Path:
        return self.directory / f"{self.name}.json"

    def save(self, polygon, frame: np.ndarray, session: str, source: str) -> Path:
        """Replaces the stored definition; raises OSError when the directory is not writable."""
        import cv2

        # uncompressed (still lossless, ~0.7 MB at 640x360): set_constraint answers only once this
        # is written, and level 1 took twice as long (66 against 30 ms on the loaded 2-core machine)
        ok, png = cv2.imencode(".png", frame, [cv2.IMWRITE_PNG_COMPRESSION, 0])
        if not ok:
            raise OSError("the frame could not be encoded as PNG")
        png = png.tobytes()
        self.directory.mkdir(parents=True, exist_ok=True)
        frame_name = f"{self.name}-{os.urandom(8).hex()}.png"
        _write_atomic(self.directory / frame_name, png)
        poly = np.asarray(polygon, float)
        record = {
            "version": STATE_VERSION,
            "polygon": poly.tolist(),
            "image_size": [int(frame.shape[1]), int(frame.shape[0])],
            "frame": frame_name,
            "frame_sha256": hashlib.sha256(png).hexdigest(),
            "session": session,
            "source": source,
            "saved_at": time.time(),
        }
        _write_atomic(self.json_path, json.dumps(record, indent=1).encode())
        try:
            fd = os.open(self.directory, os.O_RDONLY)
            try:
                os.fsync(fd)  # the renames themselves survive a power cut
            finally:
                os.close(fd)
        except OSError:
            pass
        for old in self.directory.glob(f"{self.name}-*.png"):  # earlier definitions' frames
            if old.name != frame_name and self._frame_pattern.fullmatch(old.name):
                try:
                    old.unlink()
                except OSError:
                    pass
        return self.json_path

    def load(self) -> Optional[SavedConstraint]:
        """The stored definition, None when there is none; raises StateError naming the problem."""
        import cv2

        path = self.json_path
        if not path.exists():
            return None
        try:
            record = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, ValueError) as exc:
            raise StateError(f"{path}: unreadable ({exc})") from None
        if not isinstance(record, dict) or record.get("version") != STATE_VERSION:
            raise StateError(f"{path}: not a softtrack state file of version {STATE_VERSION}")
        try:
            width, height = (int(v) for v in record["image_size"])
            frame_name = str(record["frame"])
            digest = str(record["frame_sha256"])
            session, source = str(record["session"]), str(record.get("source", ""))
            saved_at = float(record["saved_at"])
            poly = validate_polygon(record["polygon"], (width, height), self.max_vertices)
        except PolygonError as exc:
            raise StateError(f"{path}: stored polygon unusable: {exc}") from None
        except (KeyError, TypeError, ValueError) as exc:
            raise StateError(f"{path}: missing or malformed field ({exc!r})") from None
        if not self._frame_pattern.fullmatch(frame_name):
            raise StateError(f"{path}: frame file name {frame_name!r} is not one this node writes")
        try:
            png = (self.directory / frame_name).read_bytes()
        except OSError as exc:
            raise StateError(f"{path}: its frame {frame_name} is unreadable ({exc.strerror})") from None
        if hashlib.sha256(png).hexdigest() != digest:
            raise StateError(f"{path}: its frame {frame_name} does not match the stored checksum")
        frame = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
        if frame is None or (frame.shape[1], frame.shape[0]) != (width, height):
            raise StateError(f"{path}: its frame {frame_name} is not a {width}x{height} image")
        return SavedConstraint(poly, frame, session, saved_at, source)


def fit_to_size(saved: SavedConstraint, size: Tuple[int, int]) -> Tuple[np.ndarray, np.ndarray]:
    """The stored frame and polygon at ``size`` = (width, height): unchanged, or rescaled when
    only the resolution differs; raises StateError for another aspect ratio (another camera)."""
    import cv2

    if tuple(size) == saved.size:
        return saved.frame, saved.polygon
    (w0, h0), (w1, h1) = saved.size, size
    if abs((w1 / h1) / (w0 / h0) - 1.0) > ASPECT_TOLERANCE:
        raise StateError(f"the stored active constraint was drawn on a {w0}x{h0} image; the camera "
                         f"now sends {w1}x{h1} (another aspect ratio): not restored")
    frame = cv2.resize(saved.frame, (w1, h1), interpolation=cv2.INTER_AREA if w1 < w0 else cv2.INTER_LINEAR)
    scale = np.array([(w1 - 1) / max(w0 - 1, 1), (h1 - 1) / max(h0 - 1, 1)])
    return frame, saved.polygon * scale

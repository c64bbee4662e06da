"""Reading and validating the two JSON-lines files that ``softtrack evaluate`` compares.

``OUT.jsonl`` (written by ``softtrack track`` and by the baselines), one object per line::

    {"frame": i, "phase": str, "polygon": [[x, y], ...] | null, "reliability": float | null,
     "tracker_reliability": float | null, "trackers": int, "ms": float}

``GT.jsonl`` (written by ``softtrack simulate``), one object per line::

    {"frame": i, "polygon": [[x, y], ...] | null, "visibility": "SAV" | "PO" | "TO" | "OFV"}

What is an error (:class:`softtrack.cli.UserError`, one line naming file and line, exit status 2)
and what is counted and reported instead is decided here, in one place:

* errors: a missing or unreadable file, an empty file, a line that is not a JSON object, a missing
  key, a value of the wrong type, a duplicate frame number, a GT polygon with fewer than 3 points,
  a GT frame marked SAV/PO without a polygon, an unknown visibility.  These make every figure
  doubtful, so nothing is computed.
* counted: an OUT polygon with fewer than 3 points is a claim the tracker made; it is scored as a
  claimed AC with Jaccard 0 (see :mod:`.evaluate`).  Frames present in one file but not the other
  are counted there too.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np

from softtrack.cli import UserError

VISIBILITIES = ("SAV", "PO", "TO", "OFV")
#: visibilities in which the target is present (the GT polygon is not null)
PRESENT_VISIBILITIES = ("SAV", "PO")
OUT_KEYS = ("frame", "phase", "polygon", "reliability", "tracker_reliability", "trackers", "ms")
GT_KEYS = ("frame", "polygon", "visibility")


@dataclass
class OutFrame:
    """One line of OUT.jsonl.  ``polygon`` is an (N, 2) float array or None (no AC claimed)."""

    frame: int
    phase: str
    polygon: Optional[np.ndarray]
    reliability: Optional[float]
    tracker_reliability: Optional[float]
    trackers: int
    ms: float

    @property
    def claimed(self) -> bool:
        return self.polygon is not None

    @property
    def degenerate(self) -> bool:
        """A claimed polygon with fewer than 3 points (scored as Jaccard 0)."""
        return self.polygon is not None and len(self.polygon) < 3


@dataclass
class GtFrame:
    """One line of GT.jsonl."""

    frame: int
    polygon: Optional[np.ndarray]
    visibility: str
    #: optional: the fraction of the AC's area that is visible (not occluded, inside the image), as
    #: softtrack's simulator writes it; without it "half visible" falls back to the image bounds
    visible_fraction: Optional[float] = None

    @property
    def present(self) -> bool:
        """The target is present: visible entirely (SAV) or partly occluded (PO)."""
        return self.visibility in PRESENT_VISIBILITIES


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value) -> bool:
    return (isinstance(value, (int, float)) and not isinstance(value, bool)
            and math.isfinite(value))


def _where(path: Path, lineno: int) -> str:
    return f"{path}:{lineno}"


def parse_polygon(value, where: str) -> Optional[np.ndarray]:
    """A JSON polygon ``[[x, y], ...]`` or null as an (N, 2) float array or None.

    Any number of points is accepted here (the caller decides about fewer than 3); each point
    must be a pair of finite numbers.
    """
    if value is None:
        return None
    if not isinstance(value, list):
        raise UserError(f"{where}: 'polygon' must be a list of [x, y] points or null")
    for point in value:
        if not (isinstance(point, list) and len(point) == 2
                and _is_number(point[0]) and _is_number(point[1])):
            raise UserError(f"{where}: 'polygon' has a point that is not [x, y] with finite numbers:"
                            f" {json.dumps(point)[:40]}")
    return np.asarray(value, dtype=np.float64).reshape(-1, 2)


def _read_objects(path: Path, kind: str, keys) -> List[tuple]:
    """(line number, dict) for every line; errors for anything that is not a usable object."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise UserError(f"{kind} file not found: {path}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise UserError(f"cannot read {kind} file {path}: {exc}") from None
    rows = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        where = _where(path, lineno)
        if not line.strip():
            raise UserError(f"{where}: empty line (every line must be one JSON object)")
        try:
            obj = json.loads(line)
        except json.JSONDecodeError as exc:
            raise UserError(f"{where}: not JSON ({exc.msg})") from None
        if not isinstance(obj, dict):
            raise UserError(f"{where}: not a JSON object")
        missing = [key for key in keys if key not in obj]
        if missing:
            raise UserError(f"{where}: missing key(s) {', '.join(missing)}")
        if not _is_int(obj["frame"]) or obj["frame"] < 0:
            raise UserError(f"{where}: 'frame' must be a non-negative integer")
        rows.append((lineno, obj))
    if not rows:
        raise UserError(f"{kind} file is empty: {path}")
    return rows


def _check_unique(frame: int, seen: Dict[int, int], path: Path, lineno: int) -> None:
    if frame in seen:
        raise UserError(f"{_where(path, lineno)}: duplicate frame {frame}"
                        f" (first on line {seen[frame]})")
    seen[frame] = lineno


def _optional_number(obj, key, where) -> Optional[float]:
    value = obj[key]
    if value is None:
        return None
    if not _is_number(value):
        raise UserError(f"{where}: '{key}' must be a finite number or null")
    return float(value)


def load_out(path) -> Dict[int, OutFrame]:
    """Frames of a tracker output file, by frame number."""
    path = Path(path)
    frames: Dict[int, OutFrame] = {}
    seen: Dict[int, int] = {}
    for lineno, obj in _read_objects(path, "OUT", OUT_KEYS):
        where = _where(path, lineno)
        _check_unique(obj["frame"], seen, path, lineno)
        if not isinstance(obj["phase"], str):
            raise UserError(f"{where}: 'phase' must be a string")
        if not _is_int(obj["trackers"]) or obj["trackers"] < 0:
            raise UserError(f"{where}: 'trackers' must be a non-negative integer")
        if not _is_number(obj["ms"]) or obj["ms"] < 0:
            raise UserError(f"{where}: 'ms' must be a non-negative finite number")
        frames[obj["frame"]] = OutFrame(
            frame=obj["frame"], phase=obj["phase"], polygon=parse_polygon(obj["polygon"], where),
            reliability=_optional_number(obj, "reliability", where),
            tracker_reliability=_optional_number(obj, "tracker_reliability", where),
            trackers=obj["trackers"], ms=float(obj["ms"]))
    return frames


def load_gt(path) -> Dict[int, GtFrame]:
    """Frames of a ground-truth file, by frame number."""
    path = Path(path)
    frames: Dict[int, GtFrame] = {}
    seen: Dict[int, int] = {}
    for lineno, obj in _read_objects(path, "GT", GT_KEYS):
        where = _where(path, lineno)
        _check_unique(obj["frame"], seen, path, lineno)
        visibility = obj["visibility"]
        if visibility not in VISIBILITIES:
            raise UserError(f"{where}: 'visibility' must be one of {', '.join(VISIBILITIES)},"
                            f" not {json.dumps(visibility)[:20]}")
        polygon = parse_polygon(obj["polygon"], where)
        if polygon is not None and len(polygon) < 3:
            raise UserError(f"{where}: GT polygon has {len(polygon)} point(s); at least 3 needed")
        if visibility in PRESENT_VISIBILITIES and polygon is None:
            raise UserError(f"{where}: visibility {visibility} needs a polygon (it is null)")
        fraction = obj.get("visible_fraction")
        if fraction is not None and (not isinstance(fraction, (int, float)) or isinstance(fraction, bool)
                                     or not 0.0 <= fraction <= 1.0):
            raise UserError(f"{where}: 'visible_fraction' must be a number in [0, 1], "
                            f"not {json.dumps(fraction)[:20]}")
        frames[obj["frame"]] = GtFrame(frame=obj["frame"], polygon=polygon, visibility=visibility,
                                       visible_fraction=None if fraction is None else float(fraction))
    return frames


def write_out_line(stream, frame: int, phase: str, polygon, reliability, tracker_reliability,
                   trackers: int, ms: float) -> None:
    """Write one OUT.jsonl line (the format above); used by the baselines."""
    record = {
        "frame": int(frame), "phase": phase,
        "polygon": None if polygon is None else [[round(float(x), 3), round(float(y), 3)]
                                                 for x, y in np.asarray(polygon).reshape(-1, 2)],
        "reliability": None if reliability is None else float(reliability),
        "tracker_reliability": None if tracker_reliability is None else float(tracker_reliability),
        "trackers": int(trackers), "ms": round(float(ms), 3),
    }
    stream.write(json.dumps(record) + "\n")

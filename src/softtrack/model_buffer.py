"""The model buffer of 13 templates (thesis section 4.5).

A template is what re-initialization matches against the current frame: the features of the active
constraint (AC) in one past frame, with that frame's AC polygon.  The buffer keeps

* the surgeon's template (never replaced),
* the 3 with the most features,
* the 3 with the strongest mean response of their top 40 features,
* the 3 best re-initializations (highest reliability index),
* the 3 latest tracking frames with more than 65 % live trackers.

softtrack's realtime mode also bounds how far a template may be from the surgeon's drawing
(``max_refind_hops``): each template carries the number of re-finds behind its AC, and one as
many re-finds away as the bound is not kept, so a re-found AC's error cannot compound through
the buffer.

A template made with its frame's image also keeps its *appearance*: the gray image around the AC
(:class:`Patch`).  Re-finding the AC on tissue that has deformed since (``reinit.refind_deformed``)
aligns it with the current frame, and checks by it that what was found looks like the AC.

Which tracking frames may compete for a group depends on how well tracking was going in them: at
least 85 % live trackers for "most features", 75 % for "strongest response", 65 % for "latest".
The buffer is not thread-safe: the tracker mutates it from one thread only.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from typing import Callable, Dict, List, Optional

import numpy as np

from softtrack.config import TrackerConfig
from softtrack.features import FeatureSet

_ids = itertools.count()
#: the appearance patch reaches this share of the AC's size beyond its bounding box: room for
#: the Lucas-Kanade windows at the AC's rim
_PATCH_MARGIN = 0.25


@dataclass(frozen=True)
class Patch:
    """The processed gray image of a template's frame around its AC (a crop, not the frame:
    13 templates of ~100x100 px cost ~0.1 MB)."""

    gray: np.ndarray  #: uint8 crop
    origin: np.ndarray  #: (x0, y0) of the crop in the template frame's processed pixels
    #: uint8, the same crop of that frame's instrument mask (nonzero: an instrument, whose pixels
    #: an appearance check does not compare); None: none known
    exclude: Optional[np.ndarray] = None

    def to_patch(self, points: np.ndarray) -> np.ndarray:
        """Template-frame points in the crop's pixels."""
        return np.asarray(points, np.float64).reshape(-1, 2) - self.origin


@dataclass(frozen=True)
class Template:
    features: FeatureSet  #: features inside the AC, in the template frame's processed pixels
    polygon: np.ndarray  #: the AC polygon in the same pixels
    frame: int  #: index of the frame it was taken from
    source: str  #: "surgeon", "tracking" or "reinit"
    reliability: float = 1.0  #: reliability index of the re-initialization that produced it
    mean_top_response: float = 0.0
    #: re-finds between the surgeon's drawing and the AC this template was taken from (0: the
    #: drawing itself, or tracking from it without a loss)
    hops: int = 0
    #: the AC's appearance in that frame (None when the template was made without its image)
    patch: Optional[Patch] = None
    id: int = field(default_factory=lambda: next(_ids))

    @property
    def n_features(self) -> int:
        return len(self.features)


def make_template(features: FeatureSet, polygon: np.ndarray, frame: int, source: str,
                  config: TrackerConfig, reliability: float = 1.0, hops: int = 0,
                  gray: Optional[np.ndarray] = None, instruments: Optional[np.ndarray] = None) -> Template:
    """A template of ``polygon``'s AC; with ``gray`` (that frame's processed gray image) it
    keeps the AC's appearance too (:func:`crop_patch`; ``instruments``: that frame's mask)."""
    kept = features.strongest(config.max_template_features)
    poly = np.asarray(polygon, np.float64).copy()
    return Template(features=kept, polygon=poly, frame=frame,
                    source=source, reliability=reliability,
                    mean_top_response=features.mean_top_response(config.response_top_n), hops=hops,
                    patch=None if gray is None else crop_patch(gray, poly, config.lk_window, instruments))


def crop_patch(gray: np.ndarray, polygon: np.ndarray, window: int,
               instruments: Optional[np.ndarray] = None) -> Optional[Patch]:
    """The crop of ``gray`` (and of its ``instruments`` mask) around ``polygon``: its bounding box
    grown by ``_PATCH_MARGIN`` of the AC's size and by ``window`` (a Lucas-Kanade window) px,
    inside the image; None when the polygon lies outside it."""
    h, w = gray.shape[:2]
    lo, hi = polygon.min(axis=0), polygon.max(axis=0)
    grow = _PATCH_MARGIN * float(np.sqrt(max(0.0, np.prod(hi - lo)))) + window
    x0, y0 = (int(max(0, np.floor(v - grow))) for v in lo)
    x1, y1 = int(min(w, np.ceil(hi[0] + grow) + 1)), int(min(h, np.ceil(hi[1] + grow) + 1))
    if x1 - x0 < 8 or y1 - y0 < 8:
        return None
    exclude = None if instruments is None else np.ascontiguousarray(instruments[y0:y1, x0:x1]).copy()
    return Patch(gray=np.ascontiguousarray(gray[y0:y1, x0:x1]).copy(), origin=np.array([x0, y0], np.float64),
                 exclude=exclude)


class _RankedGroup:
    """Keeps the ``capacity`` templates with the highest ``score``."""

    def __init__(self, capacity: int, score: Callable[[Template], float]):
        self.capacity, self.score, self.items = capacity, score, []  # type: int, Callable, List

    def offer(self, t: Template) -> bool:
        if self.capacity <= 0:
            return False
        if len(self.items) < self.capacity:
            self.items.append(t)
            return True
        worst = min(range(len(self.items)), key=lambda i: self.score(self.items[i]))
        if self.score(t) > self.score(self.items[worst]):
            self.items[worst] = t
            return True
        return False


class _LatestGroup:
    """Keeps the ``capacity`` most recent templates."""

    def __init__(self, capacity: int):
        self.capacity, self.items = capacity, []  # type: int, List[Template]

    def offer(self, t: Template) -> bool:
        if self.capacity <= 0:
            return False
        self.items.append(t)
        del self.items[:-self.capacity]
        return True


class ModelBuffer:
    def __init__(self, config: TrackerConfig):
        self.config = config
        self.surgeon: Optional[Template] = None
        self.most_features = _RankedGroup(config.buffer_most_features, lambda t: t.n_features)
        self.strongest = _RankedGroup(config.buffer_strongest_response, lambda t: t.mean_top_response)
        self.best_reinit = _RankedGroup(config.buffer_best_reinit, lambda t: t.reliability)
        self.latest = _LatestGroup(config.buffer_latest)

    @property
    def capacity(self) -> int:
        c = self.config
        return 1 + c.buffer_most_features + c.buffer_strongest_response + c.buffer_best_reinit + c.buffer_latest

    def set_surgeon(self, t: Template) -> None:
        """The surgeon's definition: a new AC empties the buffer."""
        self.__init__(self.config)
        self.surgeon = t

    def admissible(self, t: Template) -> bool:
        """Whether ``t`` is few enough re-finds from the drawing (``max_refind_hops``) to be kept:
        a re-find from it is one hop more, and must stay within the bound."""
        return self.config.refind_allowed(t.hops + 1)

    def offer_tracking(self, t: Template, live_fraction: float) -> List[str]:
        """Offers a tracking frame's template; returns the groups that took it."""
        c, taken = self.config, []
        if not self.admissible(t):
            return taken
        if live_fraction >= c.buffer_features_live and self.most_features.offer(t):
            taken.append("most_features")
        if live_fraction >= c.buffer_response_live and self.strongest.offer(t):
            taken.append("strongest_response")
        if live_fraction > c.buffer_latest_live and self.latest.offer(t):
            taken.append("latest")
        return taken

    def offer_reinit(self, t: Template) -> bool:
        """Offers the template of a successful re-initialization (scored by its reliability)."""
        return self.admissible(t) and self.best_reinit.offer(t)

    def groups(self) -> Dict[str, List[Template]]:
        return {
            "surgeon": [self.surgeon] if self.surgeon is not None else [],
            "most_features": list(self.most_features.items),
            "strongest_response": list(self.strongest.items),
            "best_reinit": list(self.best_reinit.items),
            "latest": list(self.latest.items),
        }

    def templates(self) -> List[Template]:
        """Every distinct template (one frame may sit in several groups), surgeon's first."""
        seen, out = set(), []
        for group in self.groups().values():
            for t in group:
                if t.id not in seen:
                    seen.add(t.id)
                    out.append(t)
        return out

    def __len__(self) -> int:
        return len(self.templates())

"""First contact and contact loss from the marker displacement against a no-contact frame.

The score of a frame is the mean of the largest ``top_fraction`` of its per-pixel
|frame - reference| values (channel mean, images in [0, 1]): a stem presses a
small part of the membrane, so a whole-image mean would drown it. With ``score_frames`` n > 1
the frame is the mean of the last n frames (fewer at the start of a push), which averages the
camera's noise down while a stem's dent stays. The
no-contact reference is the mean of the first ``reference_frames`` frames (the
finger is clear of the stem at start), and is refreshed between pushes while
out of contact. The same reference is the CLM's input baseline.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from workstation.control.config import ContactConfig

F32 = npt.NDArray[np.float32]


def displacement_score(image: F32, reference: F32, top_fraction: float) -> float:
    """Mean of the largest ``top_fraction`` of |image - reference| over pixels; images (3, H, W)."""
    diff = np.abs(image - reference).mean(axis=0).ravel()  # (H*W,)
    k = max(1, round(top_fraction * diff.size))
    return float(np.partition(diff, diff.size - k)[diff.size - k:].mean())


@dataclass(frozen=True)
class ContactUpdate:
    in_contact: bool
    score: float | None  # None while the reference is still being collected
    first_contact: bool  # this frame made the first contact of the push
    lost: bool  # this frame declared the contact lost
    regained: bool  # contact again after a loss within the same push


@dataclass
class ContactTracker:
    config: ContactConfig
    reference: F32 | None = None
    in_contact: bool = False
    had_contact: bool = False  # a contact happened in this push
    _collect: list[F32] = field(default_factory=list)
    _recent: deque[F32] = field(init=False)  # the last score_frames frames
    _above: int = 0
    _below: int = 0

    def __post_init__(self) -> None:
        self._recent = deque(maxlen=self.config.score_frames)

    def new_push(self) -> None:
        """A new push starts: forget the contact history; refresh the reference if clear."""
        self.had_contact = False
        if not self.in_contact:
            self.reference = None
            self._collect.clear()
            self._recent.clear()

    def update(self, image: F32) -> ContactUpdate:
        cfg = self.config
        if self.reference is None:
            self._collect.append(image)
            if len(self._collect) >= cfg.reference_frames:
                self.reference = np.mean(np.stack(self._collect), axis=0).astype(np.float32)
                self._collect.clear()
            return ContactUpdate(False, None, False, False, False)
        if cfg.score_frames > 1:
            self._recent.append(image)
            image = np.mean(np.stack(self._recent), axis=0).astype(np.float32)
        score = displacement_score(image, self.reference, cfg.top_fraction)
        first = lost = regained = False
        if not self.in_contact:
            self._above = self._above + 1 if score >= cfg.on_score else 0
            if self._above >= cfg.on_frames:
                self.in_contact, self._below = True, 0
                first, regained = not self.had_contact, self.had_contact
                self.had_contact = True
        else:
            self._below = self._below + 1 if score < cfg.off_score else 0
            if self._below >= cfg.off_frames:
                self.in_contact, self._above, lost = False, 0, True
        return ContactUpdate(self.in_contact, score, first, lost, regained)

"""First contact and contact loss from the marker displacement against a no-contact frame.

The score of a frame is the mean of the largest ``top_fraction`` of its per-pixel
|frame - reference| values (channel mean, images in [0, 1]): a stem presses a
small part of the membrane, so a whole-image mean would drown it. With ``blur_px`` > 0 the
|difference| map is smoothed first (a Gaussian of that sigma): a dent moves several markers
together while the camera's noise differs pixel to pixel, so smoothing lowers the noise far more
than the dent (a matched filter). The score may be taken on a finer image than the models'
64 x 64 (``image_size``; the loop is given it as ``FrameInput.contact_image``): near the tip the
markers are small and a dent there all but vanishes at 64 x 64. With ``score_frames`` n > 1
the frame is the mean of the last n frames (fewer at the start of a push), which averages the
camera's noise down while a stem's dent stays. The
no-contact reference is the mean of the first ``reference_frames`` frames (the
finger is clear of the stem at start), and is refreshed between pushes while
out of contact. The same reference is the CLM's input baseline.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import cv2
import numpy as np
import numpy.typing as npt

from workstation.control.config import ContactConfig

F32 = npt.NDArray[np.float32]


def displacement_score(image: F32, reference: F32, top_fraction: float, blur_px: float = 0.0) -> float:
    """Mean of the largest ``top_fraction`` of |image - reference| over pixels, the map smoothed
    by a Gaussian of sigma ``blur_px`` pixels first when > 0; images (3, H, W)."""
    diff = np.abs(image - reference).mean(axis=0)  # (H, W)
    if blur_px > 0.0:
        diff = cv2.GaussianBlur(diff, (0, 0), blur_px, borderType=cv2.BORDER_REFLECT)
    diff = diff.ravel()  # (H*W,)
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
    """First contact and contact loss of one finger. ``reference`` is the no-contact reference of
    the model images (the CLM's baseline); the score is taken on the score images
    (``update``'s ``score_image``, the model image when none is given) against their own."""

    config: ContactConfig
    reference: F32 | None = None
    score_reference: F32 | None = None
    in_contact: bool = False
    had_contact: bool = False  # a contact happened in this push
    _collect: list[tuple[F32, F32]] = field(default_factory=list)
    _recent: deque[F32] = field(init=False)  # the last score_frames frames
    _above: int = 0
    _below: int = 0

    def __post_init__(self) -> None:
        self._recent = deque(maxlen=self.config.score_frames)

    def new_push(self) -> None:
        """A new push starts: forget the contact history; refresh the reference if clear."""
        self.had_contact = False
        if not self.in_contact:
            self.reference = self.score_reference = None
            self._collect.clear()
            self._recent.clear()

    def update(self, image: F32, score_image: F32 | None = None) -> ContactUpdate:
        """One frame: ``image`` the model image, ``score_image`` the image the score is taken on
        (``[contact] image_size``; None: the model image)."""
        cfg = self.config
        score_image = image if score_image is None else score_image
        if self.reference is None or self.score_reference is None:
            self._collect.append((image, score_image))
            if len(self._collect) >= cfg.reference_frames:
                self.reference = np.mean(np.stack([a for a, _ in self._collect]), axis=0).astype(np.float32)
                self.score_reference = np.mean(np.stack([b for _, b in self._collect]),
                                               axis=0).astype(np.float32)
                self._collect.clear()
            return ContactUpdate(False, None, False, False, False)
        if score_image.shape != self.score_reference.shape:
            raise ValueError(f"score image is {score_image.shape}, "
                             f"the reference {self.score_reference.shape}")
        if cfg.score_frames > 1:
            self._recent.append(score_image)
            score_image = np.mean(np.stack(self._recent), axis=0).astype(np.float32)
        score = displacement_score(score_image, self.score_reference, cfg.top_fraction, cfg.blur_px)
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

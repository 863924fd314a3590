"""Training windows from recorded episodes, through a pre-decoded uint8 cache.

Decoding JPEGs and resizing is done once per dataset folder into a cache
(``<data>/.cache-64/``: ``frames.npy`` uint8 (N, 3, 64, 64), ``poses.npy``
float64 (N, 6) at each frame's capture time, ``labels.npy`` float32 (N, 3) the rig's
own labels (s, depth, ds/dt from ``labels.rec``; NaN where none), and the simulator's
ground truth ``s_true.npy`` / ``force.npy``, ``index.json``), opened as memory maps, so
a training step only slices arrays. Splits are by episode, never by window,
and a seed fixes them.

Ground truth is for evaluation only. ``FrameCache.build(data)`` (what every training
command calls) returns a cache without it: reading ``s_true`` or ``force`` there raises
:class:`GroundTruthHidden`. Only an evaluation entry point asks for it
(``FrameCache.build(data, truth=True)``: ``eval``, the sim-truth ablation of ``train drift``).
Nothing a training command needs comes from the truth: the CLM's no-contact reference
frame is the first frame the rig's labels do not put in contact (the first frame of a push).

    cache = FrameCache.build(Path("data/sim-train"))
    split = split_episodes(cache.episode_names, seed=0, val_fraction=0.1)
    scaler = fit_scaler(cache, split.train)
    train = WindowDataset(cache, split.train, scaler, stride=4)
"""

from __future__ import annotations

import hashlib
import json
import logging
import random
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import numpy.typing as npt
import torch

from protocol import DecodeError, decode
from protocol.images import frame_image
from protocol.messages import RobotState, TactileFrame
from workstation.data.episode import EpisodeError, list_episodes, read_episode
from workstation.data.sync import poses_at

log = logging.getLogger(__name__)

# 3: damaged records, bad images and frames with no state within the pairing bounds left out,
# per-episode damage and skipped episodes in index.json (the number only has to differ).
# 4: the rig's labels (labels.npy), and the reference frame from them, not from the truth.
CACHE_VERSION = 4
IMAGE_SIZE = 64
CONTEXT = 5
HORIZON = 10
WINDOW = CONTEXT + HORIZON


def _signature(folders: Sequence[Path]) -> str:
    h = hashlib.sha256()
    for f in folders:
        h.update(f.name.encode())
        for name in ("meta.json", "frames.rec", "state.rec", "truth.rec", "labels.rec"):
            p = f / name
            h.update(str(p.stat().st_size if p.exists() else -1).encode())
    return h.hexdigest()


@dataclass(frozen=True)
class EpisodeSlice:
    name: str
    start: int  # first row in the cache arrays
    count: int  # frames
    reference: int  # row of the no-contact reference frame (CLM input is frame - reference)
    meta: dict[str, Any]
    # What the episode lost on the way into the cache (records, frames); {} when nothing.
    damage: dict[str, Any] = field(default_factory=dict)


EpisodeArrays = tuple[npt.NDArray[np.uint8], npt.NDArray[np.float64], npt.NDArray[np.float32],
                      npt.NDArray[np.float32], npt.NDArray[np.float32], dict[str, Any], int, dict[str, Any]]

#: Columns of ``labels.npy``: the rig's own labels of a frame (calibration: robot kinematics).
LABEL_COLUMNS = ("contact_s", "depth_m", "slide_s_per_s")


class GroundTruthHidden(AttributeError):
    """A training path asked a cache built without ground truth for it."""


def _episode_arrays(folder: Path) -> EpisodeArrays:
    """Frames, poses, s_true, force, rig labels, meta, reference row and damage of one episode.

    Damage stays local: lost records, undecodable messages, images that do not decode
    to their declared size and frames with no robot state within the pairing bounds
    are left out, counted in ``damage`` and logged; the rest of the episode is kept.
    """
    ep = read_episode(folder)
    damage: dict[str, Any] = {}
    if ep.damaged:
        damage["lost_records"] = {k: v for k, v in ep.lost.items() if v}
        log.warning("%s: %s", folder.name, ep.damage_report())
    if any(ep.truncated.values()):  # a killed recording's last record: expected, not damage
        damage["crash_tail"] = sorted(k for k, v in ep.truncated.items() if v)
    (frames, bad_f), (states, bad_s) = _decoded(ep.frames, TactileFrame), _decoded(ep.state, RobotState)
    if bad_f + bad_s:
        damage["undecodable_records"] = bad_f + bad_s
        log.warning("%s: %d undecodable records skipped", folder.name, bad_f + bad_s)
    frames.sort(key=lambda f: f.capture_wall_ns)
    # The finger's wall clock mapped onto the robot's, if the recorder measured an offset.
    offset = int(ep.meta.get("finger_to_robot_clock_ns", 0))
    stamps = np.array([f.capture_wall_ns + offset for f in frames], np.int64)
    if states and frames:
        poses = poses_at(stamps, np.array([s.stamp_wall_ns for s in states], np.int64),
                         np.array([s.position_m for s in states], float),
                         np.array([s.orientation_xyzw for s in states], float))
        # A frame with no state near it (states lost to damage, a gap) would get a stale or
        # invented pose: the live loop pairs it with none (workstation.pose_rule), so it is
        # no training data either.
        paired = np.isfinite(poses[:, 0])
        if not paired.all():
            damage["unpaired_frames"] = int((~paired).sum())
            log.warning("%s: %d of %d frames have no robot pose within the sync bounds; left out",
                        folder.name, int((~paired).sum()), len(frames))
            frames = [f for f, k in zip(frames, paired, strict=True) if k]
            stamps, poses = stamps[paired], poses[paired]
    else:
        poses = np.zeros((len(frames), 6))
    images, ok = _model_images(frames)
    if not ok.all():
        damage["bad_images"] = int((~ok).sum())
        log.warning("%s: %d frames whose image does not decode to its declared size skipped",
                    folder.name, int((~ok).sum()))
        images, stamps, poses = images[ok], stamps[ok], poses[ok]
        frames = [f for f, k in zip(frames, ok, strict=True) if k]
    s_true, force = _truth_labels(ep.truth, stamps)
    labels = _rig_labels(ep.labels, [f.capture_wall_ns for f in frames])
    in_contact = np.isfinite(labels[:, 0])
    free = np.flatnonzero(~in_contact)
    reference = int(free[0]) if len(free) else 0
    return images, poses, s_true, force, labels, ep.meta, reference, damage


def _rig_labels(records: Sequence[dict[str, Any]], capture_ns: Sequence[int]) -> npt.NDArray[np.float32]:
    """(N, 3) rig labels of the frames (matched on their capture stamp), NaN where none."""
    out = np.full((len(capture_ns), len(LABEL_COLUMNS)), np.nan, np.float32)
    by_stamp = {int(r["capture_wall_ns"]): r for r in records if "capture_wall_ns" in r}
    for i, t in enumerate(capture_ns):
        r = by_stamp.get(int(t))
        if r is None or not r.get("in_contact") or r.get("contact_s") is None:
            continue
        out[i] = [float(r["contact_s"]), float(r.get("depth_m", np.nan)),
                  float(r.get("slide_s_per_s", np.nan))]
    return out


def _model_images(frames: Sequence[TactileFrame]) -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.bool_]]:
    """The model image of each frame, and which frames gave one.

    A recorded frame whose payload does not decode, or decodes to another size than
    its header declares (a hostile or damaged frame), is that frame's loss alone.
    """
    from workstation.models.preprocess import to_model_image

    images = np.zeros((len(frames), 3, IMAGE_SIZE, IMAGE_SIZE), np.uint8)
    ok = np.ones(len(frames), bool)
    for i, f in enumerate(frames):
        try:
            images[i] = np.rint(to_model_image(frame_image(f)) * 255.0).astype(np.uint8)
        except (DecodeError, ValueError) as exc:  # DecodeError: bad bytes or a size mismatch
            log.debug("frame seq %d: %s", f.seq, exc)
            ok[i] = False
    return images, ok


M = TypeVar("M")


def _decoded(records: Sequence[dict[str, Any]], kind: type[M]) -> tuple[list[M], int]:
    """The messages of ``kind`` among an episode file's records, and how many did not decode."""
    out: list[M] = []
    bad = 0
    for rec in records:
        try:
            msg = decode(rec["msg"])
        except (DecodeError, KeyError, TypeError):
            bad += 1
            continue
        if isinstance(msg, kind):
            out.append(msg)
    return out, bad


def _truth_labels(truth: Sequence[dict[str, Any]], stamps: npt.NDArray[np.int64]
                  ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
    """s_true (NaN where unknown) and normal force: the simulator's ground truth, for evaluation."""
    n = len(stamps)
    s_true = np.full(n, np.nan, np.float32)
    force = np.zeros(n, np.float32)
    # Labels of format-1 live calibrations cover an interval of capture times rather than one frame.
    intervals = [t for t in truth if "label_from_wall_ns" in t]
    point_truth = [t for t in truth if "stamp_wall_ns" in t]
    if intervals and n:
        for t in intervals:
            inside = (stamps >= int(t["label_from_wall_ns"])) & (stamps <= int(t["label_to_wall_ns"]))
            if t.get("contact_s") is not None:
                s_true[inside] = float(t["contact_s"])
    if point_truth and n:
        _point_labels(point_truth, stamps, s_true, force)
    return s_true, force


def _point_labels(point_truth: list[dict[str, Any]], stamps: npt.NDArray[np.int64],
                  s_true: npt.NDArray[np.float32], force: npt.NDArray[np.float32]) -> npt.NDArray[np.bool_]:
    """Fill s_true and force from the truth record nearest each frame; the frames in contact."""
    n = len(stamps)
    t_stamp = np.array([int(t["stamp_wall_ns"]) for t in point_truth], np.int64)
    order = np.argsort(t_stamp)
    t_stamp = t_stamp[order]
    truth = [point_truth[i] for i in order]
    j = np.clip(np.searchsorted(t_stamp, stamps), 0, len(t_stamp) - 1)
    j_prev = np.clip(j - 1, 0, len(t_stamp) - 1)
    pick = np.where(np.abs(t_stamp[j_prev] - stamps) < np.abs(t_stamp[j] - stamps), j_prev, j)
    contact = np.zeros(n, bool)
    for i, k in enumerate(pick):
        rec = truth[int(k)]
        if abs(int(t_stamp[k]) - int(stamps[i])) > 8_000_000:  # over half a 60 Hz period: no match
            continue
        if rec.get("in_contact") and rec.get("contact_s") is not None:
            s_true[i] = float(rec["contact_s"])
            contact[i] = True
        force[i] = float(rec.get("normal_force_n", 0.0))
    return contact


class FrameCache:
    """The decoded frames, poses and rig labels of every episode in a folder; the ground truth
    (``s_true``, ``force``) only when built with ``truth=True`` (evaluation)."""

    def __init__(self, folder: Path, truth: bool = False) -> None:
        index = json.loads((folder / "index.json").read_text())
        if index.get("version") != CACHE_VERSION:
            raise EpisodeError(f"{folder}: cache version {index.get('version')}, expected {CACHE_VERSION}")
        self.folder = folder
        self.index = index
        self.has_truth = truth
        self.episodes = [EpisodeSlice(**e) for e in index["episodes"]]
        self.frames: npt.NDArray[np.uint8] = np.load(folder / "frames.npy", mmap_mode="r")
        self.poses: npt.NDArray[np.float64] = np.load(folder / "poses.npy")
        self.labels: npt.NDArray[np.float32] = np.load(folder / "labels.npy")
        self._truth: dict[str, npt.NDArray[np.float32]] = {}
        if truth:
            self._truth = {"s_true": np.load(folder / "s_true.npy"), "force": np.load(folder / "force.npy")}

    def _ground_truth(self, name: str) -> npt.NDArray[np.float32]:
        if not self.has_truth:
            raise GroundTruthHidden(f"{self.folder}: {name} is the simulator's ground truth, which training "
                                    "never reads; build the cache with truth=True to evaluate")
        return self._truth[name]

    @property
    def s_true(self) -> npt.NDArray[np.float32]:
        """The simulator's stem location per frame (NaN where unknown): evaluation only."""
        return self._ground_truth("s_true")

    @property
    def force(self) -> npt.NDArray[np.float32]:
        """The simulator's normal force per frame: evaluation only."""
        return self._ground_truth("force")

    @property
    def label_s(self) -> npt.NDArray[np.float32]:
        """The rig's contact location label per frame (NaN where none)."""
        return self.labels[:, 0]

    @property
    def episode_names(self) -> list[str]:
        return [e.name for e in self.episodes]

    def episode(self, name: str) -> EpisodeSlice:
        for e in self.episodes:
            if e.name == name:
                return e
        raise KeyError(name)

    def reference_image(self, row: int) -> npt.NDArray[np.float32]:
        """The no-contact reference frame (3, H, W) in [0, 1] of the episode holding frame ``row``."""
        for e in self.episodes:
            if e.start <= row < e.start + e.count:
                return np.asarray(self.frames[e.reference], np.float32) / np.float32(255.0)
        raise IndexError(f"row {row} is in no episode of {self.folder}")

    @staticmethod
    def default_folder(data: Path) -> Path:
        return data / f".cache-{IMAGE_SIZE}"

    @classmethod
    def build(cls, data: Path, cache: Path | None = None, include_incomplete: bool = True,
              progress: bool = False, truth: bool = False) -> FrameCache:
        """Open the cache of ``data``, (re)building it if the episodes changed; ``truth``: with
        the simulator's ground truth (evaluation entry points only).

        An episode that cannot be read (a broken ``meta.json``, another format version,
        malformed content) is skipped with a warning and listed in ``index.json``
        ("skipped"); damage inside an episode costs only the records it touches.
        """
        folders = list_episodes(data)
        if not folders:
            raise EpisodeError(f"{data}: no episodes (folders with meta.json)")
        cache = cache or cls.default_folder(data)
        sig = _signature(folders)
        index_path = cache / "index.json"
        if index_path.exists():
            try:
                old = json.loads(index_path.read_text())
                if old.get("signature") == sig and old.get("version") == CACHE_VERSION \
                        and old.get("include_incomplete") == include_incomplete:
                    _warn_reused(data, old)
                    return cls(cache, truth)
            except json.JSONDecodeError:
                pass
        parts, skipped = _read_parts(folders, include_incomplete, progress)
        for f in sorted(data.iterdir()):  # record files whose meta.json is gone: say so, once
            if f.is_dir() and not (f / "meta.json").exists() and (f / "frames.rec").exists():
                log.warning("%s: episode skipped: no meta.json beside its records", f.name)
                skipped.append({"name": f.name, "reason": "no meta.json"})
        if skipped and not parts:
            first = skipped[0]
            raise EpisodeError(f"{data}: no readable episodes ({len(skipped)} skipped; "
                               f"{first['name']}: {first['reason']})")
        cache.mkdir(parents=True, exist_ok=True)
        _write_cache(cache, parts, {"version": CACHE_VERSION, "signature": sig,
                                    "include_incomplete": include_incomplete, "image_size": IMAGE_SIZE,
                                    "skipped": skipped})
        return cls(cache, truth)


_Part = tuple[str, npt.NDArray[np.uint8], npt.NDArray[np.float64], npt.NDArray[np.float32],
              npt.NDArray[np.float32], npt.NDArray[np.float32], dict[str, Any], int, dict[str, Any]]


def _read_parts(folders: Sequence[Path], include_incomplete: bool, progress: bool
                ) -> tuple[list[_Part], list[dict[str, str]]]:
    """The arrays of every usable episode, and the episodes skipped with the reason."""
    parts: list[_Part] = []
    skipped: list[dict[str, str]] = []
    it: Any = folders
    if progress:
        from tqdm import tqdm
        it = tqdm(folders, desc="decode episodes", unit="ep")
    for f in it:
        try:
            images, poses, s_true, force, labels, meta, ref, damage = _episode_arrays(f)
        except (EpisodeError, ValueError, KeyError, TypeError) as exc:
            # One unreadable episode (a truncated meta.json, malformed truth) is that
            # episode's loss, never the dataset's.
            reason = str(exc) if isinstance(exc, EpisodeError) else f"{type(exc).__name__}: {exc}"
            log.warning("%s: episode skipped: %s", f.name, reason)
            skipped.append({"name": f.name, "reason": reason})
            continue
        if not include_incomplete and meta.get("status") != "complete":
            continue
        if len(images) == 0:
            continue
        parts.append((f.name, images, poses, s_true, force, labels, meta, ref, damage))
    return parts, skipped


def _write_cache(cache: Path, parts: Sequence[_Part], header: dict[str, Any]) -> None:
    total = sum(len(p[1]) for p in parts)
    frames = np.lib.format.open_memmap(cache / "frames.npy.tmp", mode="w+", dtype=np.uint8,
                                       shape=(total, 3, IMAGE_SIZE, IMAGE_SIZE))
    poses_all = np.zeros((total, 6))
    s_all = np.full(total, np.nan, np.float32)
    f_all = np.zeros(total, np.float32)
    l_all = np.full((total, len(LABEL_COLUMNS)), np.nan, np.float32)
    episodes = []
    row = 0
    for name, images, poses, s_true, force, labels, meta, ref, damage in parts:
        n = len(images)
        frames[row:row + n] = images
        poses_all[row:row + n] = poses
        s_all[row:row + n] = s_true
        f_all[row:row + n] = force
        l_all[row:row + n] = labels
        keep = {k: meta[k] for k in ("kind", "scene", "zone", "trajectory", "direction", "seed",
                                      "status", "finger_id", "controller") if k in meta}
        episodes.append({"name": name, "start": row, "count": n, "reference": row + ref, "meta": keep,
                         "damage": damage})
        row += n
    frames.flush()
    del frames
    (cache / "frames.npy.tmp").replace(cache / "frames.npy")
    np.save(cache / "poses.npy", poses_all)
    np.save(cache / "s_true.npy", s_all)
    np.save(cache / "force.npy", f_all)
    np.save(cache / "labels.npy", l_all)
    (cache / "index.json").write_text(json.dumps({**header, "episodes": episodes}, indent=1))


def _warn_reused(data: Path, index: dict[str, Any]) -> None:
    """A reused cache repeats, in one line, what building it skipped and lost."""
    skipped = index.get("skipped") or []
    damaged = [e["name"] for e in index.get("episodes", []) if set(e.get("damage") or {}) - {"crash_tail"}]
    if skipped or damaged:
        log.warning("%s: cache reused; %d episodes skipped, %d damaged (see %s)", data, len(skipped),
                    len(damaged), FrameCache.default_folder(data) / "index.json")


@dataclass(frozen=True)
class Split:
    train: list[str]
    val: list[str]
    test: list[str]

    def to_json(self) -> dict[str, list[str]]:
        return {"train": self.train, "val": self.val, "test": self.test}


def split_episodes(names: Sequence[str], seed: int, val_fraction: float = 0.1,
                   test_fraction: float = 0.0) -> Split:
    """A seeded split of episode names; each split gets at least one episode when asked for."""
    if not 0.0 <= val_fraction < 1.0 or not 0.0 <= test_fraction < 1.0 \
            or val_fraction + test_fraction >= 1.0:
        raise ValueError(f"fractions val={val_fraction} test={test_fraction} must be in [0, 1) "
                         "and sum to less than 1")
    order = sorted(names)
    random.Random(seed).shuffle(order)
    n = len(order)
    n_test = max(1, round(n * test_fraction)) if test_fraction > 0 else 0
    n_val = max(1, round(n * val_fraction)) if val_fraction > 0 else 0
    if n_test + n_val >= n:
        raise ValueError(f"{n} episodes are too few for a val/test split of {n_val}+{n_test}")
    return Split(train=sorted(order[n_test + n_val:]), val=sorted(order[n_test:n_test + n_val]),
                 test=sorted(order[:n_test]))


def fit_scaler(cache: FrameCache, episodes: Sequence[str]) -> Any:
    """A min-max PoseScaler fitted on the poses of ``episodes`` only (the training split)."""
    from workstation.models.scaling import PoseScaler

    rows = np.concatenate([cache.poses[e.start:e.start + e.count]
                           for e in (cache.episode(n) for n in episodes)])
    return PoseScaler.fit(rows)


def image_contact(cache: FrameCache, rows: npt.NDArray[np.int64] | None = None,
                  top_fraction: float | None = None, on_score: float | None = None) -> npt.NDArray[np.bool_]:
    """Frames the image says are in contact: the controller's displacement score on the cached
    (model-size) frame against the episode's reference frame, on its largest ``top_fraction`` of
    pixels, at or above ``on_score`` (a rig signal, no ground truth). Either left None takes the
    ``[contact]`` dataclass default (0.05, 0.03: the analytic plant's; on the membrane plant
    that misses most pushes near the tip, docs/learning.md)."""
    from workstation.control.config import ContactConfig
    from workstation.control.contact import displacement_score

    default = ContactConfig()
    cfg = ContactConfig(top_fraction=default.top_fraction if top_fraction is None else top_fraction,
                        on_score=default.on_score if on_score is None else on_score,
                        off_score=0.0)
    ref_of = np.zeros(len(cache.frames), np.int64)
    for e in cache.episodes:
        ref_of[e.start:e.start + e.count] = e.reference
    rows = np.arange(len(cache.frames)) if rows is None else rows
    out = np.zeros(len(rows), bool)
    for i, r in enumerate(rows):
        img = np.asarray(cache.frames[r], np.float32) / np.float32(255.0)
        ref = np.asarray(cache.frames[ref_of[r]], np.float32) / np.float32(255.0)
        out[i] = displacement_score(img, ref, cfg.top_fraction) >= cfg.on_score
    return out


class WindowDataset(torch.utils.data.Dataset[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]):
    """Windows of ``window`` consecutive frames of one episode.

    Item: ``frames`` float32 (window, 3, 64, 64) in [0, 1], ``poses`` float32
    (window, 6) scaled, ``s_label`` float32 (window,): the rig's contact location label
    (NaN where none; never the simulator's truth). ``contact_only`` keeps windows with at
    least one frame the image puts in contact (:func:`image_contact`).
    """

    def __init__(self, cache: FrameCache, episodes: Sequence[str], scaler: Any,
                 window: int = WINDOW, stride: int = 1, contact_only: bool = False) -> None:
        if window < 2 or stride < 1:
            raise ValueError(f"window must be >= 2 and stride >= 1, got {window}, {stride}")
        self.cache = cache
        self.window = window
        self.starts: list[int] = []
        self.episode_of: list[str] = []
        touching = image_contact(cache) if contact_only else None
        for name in episodes:
            e = cache.episode(name)
            for k in range(0, e.count - window + 1, stride):
                row = e.start + k
                if touching is not None and not touching[row:row + window].any():
                    continue
                self.starts.append(row)
                self.episode_of.append(name)
        self.poses_scaled = np.asarray(scaler.transform(cache.poses), np.float32) if len(cache.poses) \
            else np.zeros((0, 6), np.float32)

    def __len__(self) -> int:
        return len(self.starts)

    def __getitem__(self, i: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        r = self.starts[i]
        frames = torch.from_numpy(np.asarray(self.cache.frames[r:r + self.window], np.float32) / 255.0)
        poses = torch.from_numpy(self.poses_scaled[r:r + self.window])
        s_label = torch.from_numpy(np.asarray(self.cache.label_s[r:r + self.window], np.float32))
        return frames, poses, s_label


def windows_loader(ds: WindowDataset, batch_size: int, shuffle: bool, seed: int,
                   drop_last: bool = False) -> torch.utils.data.DataLoader[Any]:
    """Single-process loader: slicing the memmap is far cheaper than a TFM step."""
    g = torch.Generator()
    g.manual_seed(seed)
    return torch.utils.data.DataLoader(ds, batch_size=batch_size, shuffle=shuffle, generator=g,
                                       drop_last=drop_last, num_workers=0)

"""``tfm-workstation sim ...`` run to completion through the real CLI entry point."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from workstation.cli import main


def test_render_examples_writes_rest_base_and_mid_contact_pngs(tmp_path: Path) -> None:
    assert main(["sim", "render-examples", "--out", str(tmp_path / "fig")]) == 0
    names = ("rest", "contact_base", "contact_mid")
    imgs: dict[str, np.ndarray] = {}
    for name in names:
        img = cv2.imread(str(tmp_path / "fig" / f"{name}.png"))
        assert img is not None and img.shape == (240, 320, 3), name
        imgs[name] = img
        small = cv2.imread(str(tmp_path / "fig" / f"{name}_64.png"))
        assert small is not None and small.shape == (64, 64, 3)
    strip = cv2.imread(str(tmp_path / "fig" / "fig_5_2.png"))
    assert strip is not None and strip.shape == (240, 960, 3)
    rest = imgs["rest"].astype(int)
    base = np.abs(imgs["contact_base"].astype(int) - rest).sum(axis=2)
    mid = np.abs(imgs["contact_mid"].astype(int) - rest).sum(axis=2)
    assert base.sum() > 0 and mid.sum() > 0

    # Near the base is far from the image centre, mid-way nearer to it (far rows sit near the centre).
    def radius(diff: np.ndarray) -> float:
        ys, xs = np.nonzero(diff > 0.5 * diff.max())
        return float(np.hypot(xs - 159.5, ys - 119.5).mean())
    assert radius(base) > radius(mid) + 10.0


def test_info_describes_the_scene_as_json(tmp_path: Path) -> None:
    out = tmp_path / "info.json"
    assert main(["sim", "info", "--scene", "cluster", "--zone", "1", "--seed", "4", "--json", str(out)]) == 0
    info = json.loads(out.read_text())
    assert info["scene"]["scene"] == "cluster" and len(info["stems"]) == info["scene"]["cluster_stems"]
    assert 0.55 <= info["target_s"] <= 0.80
    assert info["default_push"]["distance_m"] > 0.0 and info["camera"]["markers"] == 72


def test_push_reports_sliding_and_config_file_is_used(tmp_path: Path) -> None:
    cfg = tmp_path / "sim.toml"
    cfg.write_text('[sim]\nscene = "single"\nzone = 2\nseed = 3\n')
    out = tmp_path / "push.json"
    frames = tmp_path / "frames"
    assert main(["sim", "push", "--config", str(cfg), "--json", str(out), "--frames-out", str(frames),
                 "--frame-every", "30"]) == 0
    result = json.loads(out.read_text())
    assert result["scene"]["zone"] == 2 and result["contact_steps"] > 100
    assert result["s_last"] - result["s_first"] > 0.05 and result["lost_at_s"] is None
    assert len(list(frames.glob("frame_*.png"))) == -(-result["frames"] // 30)


def test_bad_arguments_are_reported(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sim", "render-examples", "--out", str(tmp_path), "--force-n", "-1"]) == 2
    assert "--force-n" in capsys.readouterr().err
    bad = tmp_path / "bad.toml"
    bad.write_text("[sim]\nzone = 9\n")
    assert main(["sim", "info", "--config", str(bad)]) == 2
    assert "zone" in capsys.readouterr().err

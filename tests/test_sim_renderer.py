"""The tactile renderer on its own (no MuJoCo): membrane mechanics, camera, noise, the 64x64 view."""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from workstation.data.calibration import CalibrationConfig
from workstation.models.preprocess import to_model_image
from workstation.sim.renderer import MembraneContact, RendererConfig, TactileRenderer, membrane_radius_m

MARKER_THRESHOLD_DN = 65  # between the lit membrane (< 40 DN) and a marker's core (> 80 DN)


def blobs(img: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centroids (N, 2), areas (N,) and major axes (N,) px of the bright markers in a BGR image."""
    gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    mask = (gray > MARKER_THRESHOLD_DN).astype(np.uint8)
    n, labels, stats, cent = cv2.connectedComponentsWithStats(mask)
    major = np.zeros(n - 1)
    for k in range(1, n):
        ys, xs = np.nonzero(labels == k)
        if len(xs) >= 3:
            # The longer axis of the blob's second-moment ellipse: 4 sqrt(largest eigenvalue).
            largest = float(np.linalg.eigvalsh(np.cov(np.stack([xs, ys])))[-1])
            major[k - 1] = 4.0 * math.sqrt(max(largest, 0.0))
    return cent[1:], stats[1:, cv2.CC_STAT_AREA].astype(float), major


def contact_at(s: float, force_n: float, phi: float = np.pi / 2, shear: np.ndarray | None = None
               ) -> MembraneContact:
    r = float(membrane_radius_m(s))
    point = np.array([s * 0.060, r * np.sin(phi), r * np.cos(phi)])
    return MembraneContact(point_F=point, normal_force_n=force_n,
                           shear_F=np.zeros(3) if shear is None else shear)


def _owners(renderer: TactileRenderer, contacts: tuple[MembraneContact, ...], img: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray]:
    """For each marker wholly in view: the index of the blob nearest its centre, and the distance."""
    centres, _, _ = blobs(img)
    uv = renderer.marker_image_positions(contacts)[renderer.visible(contacts)]
    d = np.linalg.norm(uv[:, None, :] - centres[None, :, :], axis=2)
    return d.argmin(axis=1), d.min(axis=1)


@pytest.mark.parametrize("seed", [0, 5])
@pytest.mark.parametrize("pitch", [0.004, 0.005])
def test_every_marker_in_view_is_one_blob_at_rest(seed: int, pitch: float) -> None:
    r = TactileRenderer(RendererConfig(marker_pitch_m=pitch), seed=seed)
    img = r.render((), frame_index=3)
    assert img.shape == (480, 640, 3) and img.dtype == np.uint8
    owner, dist = _owners(r, (), img)
    assert r.visible().sum() >= 0.85 * r.marker_count
    assert len(set(owner.tolist())) == len(owner) and dist.max() < 1.0  # one blob each, where expected
    # Far rows appear small and near the tip (the bottom centre); near rows big, near the top.
    centres, areas, _ = blobs(img)
    radius = np.hypot(centres[:, 0] - 319.5, centres[:, 1] - 479.5)
    near, far = areas[radius > np.percentile(radius, 75)], areas[radius < np.percentile(radius, 25)]
    assert near.mean() > 3.0 * far.mean()


def test_the_membrane_fills_the_frame() -> None:
    """No dark half: the flat back is out of the frame, only the corners beyond the base ring are dark."""
    img = TactileRenderer(RendererConfig(noise_std=0.0)).render(())
    gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY).astype(float)
    lit = gray > 0.5 * np.median(gray)
    assert lit.mean() > 0.85
    assert lit[240:].mean() > 0.99  # the lower half is membrane (it was the flat back's black)
    assert not lit[:40, :40].any() and not lit[:40, -40:].any()  # beyond the base ring


def test_the_spread_load_is_a_uniform_pressure_on_the_contact_circle() -> None:
    """The kernel's near field is the surface displacement of a uniform pressure on a circle of the
    contact radius (Johnson 1985), checked against summing a point load's 1/rho over the disc; it
    is 2 at the centre (twice the point load's at distance a), 4/pi on the edge, 1/x far away."""
    from workstation.sim.renderer import uniform_load_profile, uniform_load_slope_over_x

    n = 1200
    u = (np.arange(n) + 0.5) / n * 2.0 - 1.0
    gx, gy = np.meshgrid(u, u)
    disc = gx ** 2 + gy ** 2 <= 1.0
    for x in (0.3, 0.8, 1.25, 2.0, 6.0):
        summed = float(np.sum(1.0 / np.hypot(gx - x, gy)[disc]) * (2.0 / n) ** 2 / math.pi)
        assert float(uniform_load_profile(x)) == pytest.approx(summed, rel=2e-3), x
    assert float(uniform_load_profile(0.0)) == pytest.approx(2.0, rel=1e-9)
    assert float(uniform_load_profile(1.0)) == pytest.approx(4.0 / math.pi, rel=1e-6)
    assert float(uniform_load_profile(300.0)) == pytest.approx(1.0 / 300.0, rel=1e-5)  # past the table
    xs = np.linspace(0.05, 10.0, 4001)
    numeric = np.gradient(uniform_load_profile(xs), xs) / xs
    # Away from the circle's edge (where the slope is log-singular) and from the grid's one-sided ends.
    keep = (np.abs(xs - 1.0) > 0.05) & (np.arange(len(xs)) > 0) & (np.arange(len(xs)) < len(xs) - 1)
    assert np.allclose(uniform_load_slope_over_x(xs)[keep], numeric[keep], rtol=0.02, atol=1e-4)
    assert float(uniform_load_slope_over_x(0.0)) == -1.0
    c = RendererConfig()
    h = float(membrane_radius_m(0.5))
    a = c.contact_radius_m
    assert c.kernel(0.0, h) == pytest.approx(2.0 / a - 1.0 / math.sqrt(a * a + 4 * h * h), rel=1e-9)


def test_dent_and_shear_at_the_contact_follow_the_half_space_kernels() -> None:
    """Under the contact the marker moves by P / k_n inwards and Q / k_t along Q; far away, ~nothing."""
    c = RendererConfig(noise_std=0.0)
    r = TactileRenderer(c)
    for s in (0.2, 0.5, 0.8):
        nearest = int(np.argmin(np.abs(r.marker_s - s) + np.abs(r.marker_phi - np.pi / 2)))
        s_m = float(r.marker_s[nearest])
        point = r.rest_F[nearest] - c.skin_thickness_m * r.inward_F[nearest]  # on the outer surface
        force = 0.1
        disp, dent, _ = r.displacement_field((MembraneContact(point, force, np.zeros(3)),))
        # The skin's 1 mm between load and marker adds to the regularisation: within 15 %.
        assert dent[nearest] == pytest.approx(force / c.normal_stiffness_n_m(s_m), rel=0.15)
        assert float(disp[nearest] @ r.inward_F[nearest]) == pytest.approx(dent[nearest], rel=1e-9)
        far = np.linalg.norm(r.rest_F - point, axis=1) > 0.02
        assert np.abs(dent[far]).max() < 0.1 * dent[nearest]
        q = np.array([0.05, 0.0, 0.0])  # towards the tip
        disp_q, _, _ = r.displacement_field((MembraneContact(point, 1e-9, q),))
        assert disp_q[nearest, 0] == pytest.approx(0.05 / c.shear_stiffness_n_m(s_m), rel=0.2)
    # Nearly incompressible silicone: the tangential membrane is softer than the normal one by ~(1 - nu/2).
    assert c.shear_stiffness_n_m(0.5) < c.normal_stiffness_n_m(0.5)


def test_marker_displacement_grows_with_force_and_sits_at_the_contact() -> None:
    r = TactileRenderer(RendererConfig(noise_std=0.0))
    rest_img = r.render(())
    truth_rest = r.marker_image_positions()
    s_contact = 0.3
    moved_most = []
    for force in (0.05, 0.1, 0.2, 0.4):
        contacts = (contact_at(s_contact, force),)
        img = r.render(contacts)
        diff = np.abs(img.astype(int) - rest_img.astype(int)).sum(axis=2)
        # Where the image changed most is where the contact is: the projected contact point.
        uv_c, _ = r.project(contacts[0].point_F[None, :])
        ys, xs = np.nonzero(diff > 0.5 * diff.max())
        assert np.linalg.norm(np.stack([xs, ys], axis=1).mean(axis=0) - uv_c[0]) < 50.0
        disp = np.linalg.norm(r.marker_image_positions(contacts) - truth_rest, axis=1)
        near = np.linalg.norm(r.rest_F - contacts[0].point_F, axis=1) < 0.004
        assert near[int(np.argmax(disp))]  # a marker under the contact moves the most
        assert np.median(disp) < 0.1 * disp.max()  # far ones hardly at all
        moved_most.append(float(disp.max()))
    assert all(b > a for a, b in itertools.pairwise(moved_most)), moved_most


def test_shear_moves_markers_along_it() -> None:
    r = TactileRenderer(RendererConfig(noise_std=0.0))
    base = r.marker_image_positions((contact_at(0.3, 0.1),))
    tipward = r.marker_image_positions((contact_at(0.3, 0.1, shear=np.array([0.05, 0.0, 0.0])),))
    round_arc = r.marker_image_positions((contact_at(0.3, 0.1, shear=np.array([0.0, 0.0, 0.05])),))
    nearest = int(np.argmin(np.abs(r.marker_s - 0.3) + np.abs(r.marker_phi - np.pi / 2)))
    # Towards the tip is towards the bottom centre of the frame (the axis's image); +Z is image right.
    # The camera looks down the cone, so motion along it is foreshortened: it shows less than
    # the same shear round the arc, which the camera sees face-on.
    axis = np.array([319.5, 479.5])
    along = np.linalg.norm(base[nearest] - axis) - np.linalg.norm(tipward[nearest] - axis)
    across = round_arc[nearest, 0] - base[nearest, 0]
    assert 0.3 < along < across and across > 2.0, (along, across)


@pytest.mark.parametrize("depth_mm", [1, 2, 3, 4, 5])
def test_markers_grow_little_and_do_not_merge_under_the_thesis_presses(depth_mm: int) -> None:
    """The CLM calibration's presses (10 locations 5 mm apart, 1 mm steps): a dot's apparent size
    (its longer axis: distance to the lens) grows by at most 30 %, and at 1 mm no two dots merge.

    Deeper, the camera's grazing view of the dent's far wall lines a dot up behind its neighbour
    on the next ring (occlusion, as a real camera down the cone would see it): at most 2 pairs."""
    c = RendererConfig(noise_std=0.0)
    r = TactileRenderer(c)
    rest = r.render(())
    _, _, rest_major = blobs(rest)
    owner0, _ = _owners(r, (), rest)
    for s in CalibrationConfig().locations_s():
        contacts = (contact_at(s, c.normal_stiffness_n_m(s) * depth_mm / 1000.0),)
        img = r.render(contacts)
        drawn = r.marker_image_axes(contacts)[:, 1] / r.marker_image_axes()[:, 1]
        assert drawn.max() <= 1.3, (s, drawn.max())
        owner, dist = _owners(r, contacts, img)
        _, _, major = blobs(img)
        merged = len(owner) - len(set(owner.tolist()))
        if depth_mm <= 1:
            assert merged == 0, (s, depth_mm)
            # Measured in the image: every dot's blob keeps its longer axis within 30 % (+1 px of
            # antialiasing) of its size at rest.
            assert np.all(major[owner] <= 1.3 * rest_major[owner0] + 1.0), s
            assert dist.max() < 3.0  # no dot vanished
        else:
            assert merged <= 2, (s, depth_mm, merged)


def test_noise_is_deterministic_and_seeded() -> None:
    a = TactileRenderer(seed=1).render((), frame_index=10)
    b = TactileRenderer(seed=1).render((), frame_index=10)
    c = TactileRenderer(seed=2).render((), frame_index=10)
    d = TactileRenderer(seed=1).render((), frame_index=11)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c) and not np.array_equal(a, d)


def test_no_two_frames_of_a_push_share_their_noise() -> None:
    """The sim steps 1 ms and renders at 60 Hz, so frame indices advance by 16 or 17 steps. A
    short bank of noise frames cycled by index repeated every third frame's noise exactly (copy
    last then scored zero on the noise); every frame's noise must be its own."""
    seed = 5
    clean = TactileRenderer(RendererConfig(noise_std=0.0), seed=seed).render(()).astype(np.float32)
    r = TactileRenderer(seed=seed)
    indices = [round(i * 1000 / 60) for i in range(48)]  # 0, 17, 33, 50, ...: 0.8 s of frames
    noise = np.stack([r.render((), frame_index=k).astype(np.float32) - clean for k in indices])
    flat = noise.reshape(len(indices), -1)
    assert 1.4 < float(flat.std()) < 2.6  # the configured 2 DN, less what saturates at black
    corr = np.corrcoef(flat)
    off_diagonal = corr[~np.eye(len(indices), dtype=bool)]
    assert float(np.abs(off_diagonal).max()) < 0.05, "two frames share their noise"
    # and on the models' 64 x 64 view, where the noise averages down, still frame by frame
    small = np.stack([to_model_image(np.clip(clean + n, 0, 255).astype(np.uint8)).astype(np.float32)
                      for n in noise])
    diffs = np.abs(np.diff(small, axis=0)).mean(axis=(1, 2, 3))
    assert float(diffs.min()) > 0.5 * float(np.median(diffs))


def test_s_can_be_read_off_the_64x64_model_image() -> None:
    """Nearest-template localisation on the models' input recovers s at other forces and noise."""
    r = TactileRenderer(seed=3)
    rest = to_model_image(r.render((), frame_index=0))

    def diff(s: float, force: float, frame: int) -> np.ndarray:
        d = (to_model_image(r.render((contact_at(s, force),), frame_index=frame)) - rest).ravel()
        return d / np.linalg.norm(d)

    grid = np.linspace(0.05, 0.95, 19)
    templates = np.stack([diff(s, 0.2, 1) for s in grid])
    errors = [abs(float(grid[np.argmax(templates @ diff(s, f, 7))]) - s)
              for s in np.linspace(0.1, 0.9, 17) for f in (0.08, 0.35)]
    assert np.mean(errors) < 0.04 and np.max(errors) < 0.1, errors


def test_bad_config_is_refused_with_the_field_name() -> None:
    with pytest.raises(ValueError, match="marker_pitch_m"):
        RendererConfig(marker_pitch_m=0.0)
    with pytest.raises(ValueError, match="young_pa"):
        RendererConfig(young_pa=0.0)
    with pytest.raises(ValueError, match="marker_radius_m"):
        RendererConfig(marker_radius_m=0.002, marker_pitch_m=0.003)


def test_nonfinite_contacts_are_ignored_not_drawn() -> None:
    r = TactileRenderer(RendererConfig(noise_std=0.0))
    bad = MembraneContact(point_F=np.array([0.03, 0.006, 0.0]), normal_force_n=float("nan"),
                          shear_F=np.zeros(3))
    assert np.array_equal(r.render((bad,)), r.render(()))


def test_the_renderer_is_chosen_by_name_and_the_first_one_refuses_a_renderer_table() -> None:
    from workstation.sim.cameras import make_camera, model_renderer
    from workstation.sim.renderer import RendererConfig as MembraneConfig
    from workstation.sim.renderer_v1 import AnalyticRenderer
    from workstation.sim.scene import DEFAULT_RENDERER, shipped_renderer

    assert isinstance(make_camera("analytic-v1"), AnalyticRenderer)
    assert make_camera("analytic-v1").render(()).shape == (240, 320, 3)
    assert not isinstance(make_camera("membrane"), AnalyticRenderer)
    with pytest.raises(ValueError, match="sets the membrane renderer"):
        make_camera("analytic-v1", MembraneConfig())
    with pytest.raises(ValueError, match="renderer must be one of"):
        make_camera("gelsight")
    assert model_renderer(None) == "membrane"
    assert model_renderer({"sim_renderer": "analytic-v1"}) == "analytic-v1"
    assert DEFAULT_RENDERER == shipped_renderer()  # what the shipped folder's manifest says


def test_a_model_folder_says_which_renderer_it_knows(tmp_path: Path) -> None:
    """One reader of the manifest for the demo, the bridges' default and the shipped folder."""
    import json

    from workstation.demo.demo import _trained_renderer
    from workstation.models import DEFAULT_MODEL_DIR
    from workstation.sim.scene import folder_renderer, shipped_renderer

    assert folder_renderer(tmp_path) == "membrane"  # no manifest: it says nothing
    (tmp_path / "model.json").write_text(json.dumps({"meta": {"sim_renderer": "analytic-v1"}}))
    assert folder_renderer(tmp_path) == _trained_renderer(tmp_path) == "analytic-v1"
    (tmp_path / "model.json").write_text(json.dumps({"meta": {"sim_renderer": "gelsight"}}))
    with pytest.raises(ValueError, match=r"meta\.sim_renderer must be one of"):
        _trained_renderer(tmp_path)
    assert shipped_renderer() == folder_renderer(DEFAULT_MODEL_DIR)

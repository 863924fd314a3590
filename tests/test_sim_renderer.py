"""The tactile renderer on its own (no MuJoCo): markers, contacts, noise, the 64x64 model view."""

from __future__ import annotations

import itertools

import cv2
import numpy as np
import pytest

from workstation.models.preprocess import to_model_image
from workstation.sim.renderer import MembraneContact, RendererConfig, TactileRenderer
from workstation.sim.scene import cone_radius_m

MARKER_THRESHOLD_DN = 65  # between the lit background (< 40 DN) and a marker's core (> 100 DN)


def blobs(img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centroids (N, 2) and areas (N,) of the bright markers in a BGR image."""
    gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    _, _, stats, cent = cv2.connectedComponentsWithStats((gray > MARKER_THRESHOLD_DN).astype(np.uint8))
    return cent[1:], stats[1:, cv2.CC_STAT_AREA].astype(float)


def contact_at(s: float, force_n: float, phi: float = np.pi / 2, shear: np.ndarray | None = None
               ) -> MembraneContact:
    r = cone_radius_m(s)
    point = np.array([s * 0.060, r * np.sin(phi), r * np.cos(phi)])
    return MembraneContact(point_F=point, normal_force_n=force_n,
                           shear_F=np.zeros(3) if shear is None else shear)


@pytest.mark.parametrize("seed", [0, 5])
@pytest.mark.parametrize(("rows", "columns"), [(8, 9), (6, 7)])
def test_marker_count_at_rest_is_as_designed(seed: int, rows: int, columns: int) -> None:
    r = TactileRenderer(RendererConfig(rows=rows, columns=columns), seed=seed)
    img = r.render((), frame_index=3)
    assert img.shape == (240, 320, 3) and img.dtype == np.uint8
    centres, _ = blobs(img)
    assert len(centres) == rows * columns == r.config.marker_count
    # Far rows appear small and near the image centre: blob area shrinks towards the centre.
    _, areas = blobs(img)
    radius = np.hypot(centres[:, 0] - 159.5, centres[:, 1] - 119.5)
    near, far = areas[radius > np.percentile(radius, 75)], areas[radius < np.percentile(radius, 25)]
    assert near.mean() > 3.0 * far.mean()


def _matched_displacement(rest: np.ndarray, pressed: np.ndarray) -> np.ndarray:
    """For each rest marker, the distance to the nearest marker in the pressed image."""
    d = np.linalg.norm(rest[:, None, :] - pressed[None, :, :], axis=2)
    return d.min(axis=1)


def test_marker_displacement_grows_with_force_and_sits_at_the_contact() -> None:
    r = TactileRenderer(RendererConfig(noise_std=0.0))
    rest_img = r.render(())
    rest, _ = blobs(rest_img)
    truth_rest = r.marker_image_positions()
    s_contact = 0.3
    means = []
    for force in (0.01, 0.03, 0.06, 0.12):
        img = r.render((contact_at(s_contact, force),))
        diff = np.abs(img.astype(int) - rest_img.astype(int)).sum(axis=2)
        # Where the image changed most is where the contact is: the projected contact point.
        uv_c, _ = r.project(contact_at(s_contact, force).point_F[None, :])
        ys, xs = np.nonzero(diff > 0.5 * diff.max())
        changed = np.stack([xs, ys], axis=1).astype(float)
        assert np.linalg.norm(changed.mean(axis=0) - uv_c[0]) < 25.0
        moved = r.marker_image_positions((contact_at(s_contact, force),))
        disp = np.linalg.norm(moved - truth_rest, axis=1)
        nearest = int(np.argmin(np.abs(r.marker_s - s_contact) + np.abs(r.marker_phi - np.pi / 2)))
        # The marker nearest the contact moves (almost) the most, far ones hardly at all.
        assert disp[nearest] >= 0.8 * disp.max()
        assert np.median(disp) < 0.2 * disp.max()
        # And the image agrees: blobs detected in the pressed image moved that much.
        pressed, _ = blobs(img)
        matched = _matched_displacement(rest, pressed)
        means.append(float(np.sort(matched)[-5:].mean()))
    assert all(b > a for a, b in itertools.pairwise(means)), means


def test_pressed_markers_look_bigger() -> None:
    r = TactileRenderer(RendererConfig(noise_std=0.0))
    _, rest_areas = blobs(r.render(()))
    _, pressed_areas = blobs(r.render((contact_at(0.2, 0.3),)))
    assert pressed_areas.max() > 1.3 * rest_areas.max()


def test_shear_moves_markers_along_it() -> None:
    r = TactileRenderer(RendererConfig(noise_std=0.0))
    base = r.marker_image_positions((contact_at(0.3, 0.1),))
    tipward = r.marker_image_positions((contact_at(0.3, 0.1, shear=np.array([0.05, 0.0, 0.0])),))
    nearest = int(np.argmin(np.abs(r.marker_s - 0.3) + np.abs(r.marker_phi - np.pi / 2)))
    # Towards the tip is towards the image centre (up-centre of the frame for the contact line).
    centre = np.array([159.5, 119.5])
    assert np.linalg.norm(tipward[nearest] - centre) < np.linalg.norm(base[nearest] - centre) - 0.5


def test_noise_is_deterministic_and_seeded() -> None:
    a = TactileRenderer(seed=1).render((), frame_index=10)
    b = TactileRenderer(seed=1).render((), frame_index=10)
    c = TactileRenderer(seed=2).render((), frame_index=10)
    d = TactileRenderer(seed=1).render((), frame_index=11)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c) and not np.array_equal(a, d)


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
    with pytest.raises(ValueError, match="rows"):
        RendererConfig(rows=1)
    with pytest.raises(ValueError, match="stiffness_n_m"):
        RendererConfig(stiffness_n_m=0.0)


def test_nonfinite_contacts_are_ignored_not_drawn() -> None:
    r = TactileRenderer(RendererConfig(noise_std=0.0))
    bad = MembraneContact(point_F=np.array([0.03, 0.006, 0.0]), normal_force_n=float("nan"),
                          shear_F=np.zeros(3))
    assert np.array_equal(r.render((bad,)), r.render(()))

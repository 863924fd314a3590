"""Tactile camera renderer: the markers inside the half-cone membrane as the base camera sees them.

Needs only numpy and OpenCV (no MuJoCo), so it can be tested on its own:

    from workstation.sim.renderer import MembraneContact, TactileRenderer
    r = TactileRenderer()
    rest = r.render(())
    pressed = r.render((MembraneContact(np.array([0.03, 0.006, 0.0]), 0.5, np.zeros(3)),))

Model, in the finger frame F (origin at the base, +X to the tip, membrane on +Y):

- **The finger** is a TacTip-like body (the thesis's finger is "similar to TacTip"):
  a thin printed skin whose inner surface carries the markers, filled with a soft,
  clear silicone gel down to the axis. Markers are dots printed at a fixed pitch:
  rings every ``marker_pitch_m`` along the axis, and in each ring as many dots round
  the half arc as fit at that pitch (fewer towards the thin tip).
- **Mechanics** (linear elasticity, superposed over contacts as Taxim superposes its
  marker motion fields): a normal load P at a contact dents the gel like an elastic
  half-space (Boussinesq), a tangential load Q shears it (Cerruti). The load is spread
  evenly over the contact radius ``a``: the surface displacement of a uniform pressure on a
  circle (Johnson, *Contact Mechanics*, 1985, sec. 3.4; complete elliptic integrals), g(rho /
  a) / a, which is the point load's 1/rho outside the circle and twice the load's mean 1/rho
  (2/a) at its centre. The rigid core at depth h (the local cone radius) cuts it off with an
  image load at 2h: f(rho) = g(rho/a)/a - 1/sqrt(rho^2+a^2+4h^2).
  Surface displacement of a marker at distance rho:

      normal      w = (1 - nu^2) / (pi E) * P * f(rho)                 (along the inward normal)
      tangential  u = (1 + nu) / (pi E) * f(rho) * [(1 - nu) Q + nu (Q . e) e]   (e: unit rho)

  The dent cannot go through the core: it saturates smoothly at ``max_indent_frac`` of
  the local radius. The loads are MuJoCo's contact forces: the normal force, and the
  tangential (friction) force, which is what sticks and slips: while the stem sticks, the
  friction force grows with the load and drags the markers with the contact (at most
  ``mu_static x P``); when it slips the force drops to ``mu_kinetic x P`` and the markers
  spring part of the way back (the plant's friction model, workstation/sim/world.py).
- **Camera**: it sits ``camera_setback_m`` behind the base on the axis, looking along
  +X; its lens maps the angle off the axis theta to an image radius ``rho = R (theta /
  theta_max) ** gamma`` (``gamma < 1``: wide and centre-magnifying, so the tip half of
  the finger is not squeezed into a few pixels). The frame is the membrane half of the
  lens's image circle: the axis sits at the bottom edge's centre, image up is F's +Y (the
  contact line is the vertical centre line, the tip at the bottom centre, the base ring
  at the top edge) and image right is F's +Z, so the flat back (nothing to see) lies just
  below the frame and the membrane fills it but for the two top corners beyond the base
  ring. A Raspberry Pi camera reads such a window out of its sensor (a scaler crop).
- **Appearance** changes only as the geometry does: a dot's image size follows its
  distance to the lens and the skin's stretch; its brightness the LED's inverse-square
  fall-off (the LED sits by the lens). Sensor noise is a deterministic function of
  (seed, frame index).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from workstation.geometry import BASE_RADIUS_M, FINGER_LENGTH_M, TIP_RADIUS_M

Array = npt.NDArray[np.float64]

TAPER = (BASE_RADIUS_M - TIP_RADIUS_M) / FINGER_LENGTH_M  # radius lost per metre along the axis


@dataclass(frozen=True, eq=False)  # holds arrays
class MembraneContact:
    """One contact on the membrane, all in F."""

    point_F: Array  # (3,) contact point, m
    normal_force_n: float  # >= 0, pressing into the membrane
    shear_F: Array  # (3,) tangential force the contact exerts on the membrane, N


@dataclass(frozen=True)
class RendererConfig:
    """The ``[renderer]`` table: the tactile camera and the membrane (sources in docs/sim.md)."""

    width_px: int = 640  # the finger camera's 4:3 frame
    height_px: int = 480
    # -- camera ----------------------------------------------------------------------------
    camera_setback_m: float = 0.004  # lens behind the membrane's base, on the axis
    lens_gamma: float = 0.55  # rho ~ theta ** gamma (1 = equidistant fisheye)
    image_radius_frac: float = 1.0  # base ring's image radius / frame height
    # -- marker pattern --------------------------------------------------------------------
    marker_pitch_m: float = 0.004  # dot spacing, along the axis and round the arc
    marker_radius_m: float = 0.0005  # printed dot radius
    first_row_s: float = 0.05  # s of the ring nearest the camera
    last_row_s: float = 0.93  # s of the ring nearest the tip
    arc_margin_rad: float = 0.12  # first and last dot of a ring this far from the flat back
    skin_thickness_m: float = 0.001  # markers sit on the skin's inner surface
    # -- mechanics -------------------------------------------------------------------------
    young_pa: float = 6.9e4  # Young's modulus of the gel (a soft silicone, e.g. Ecoflex 00-30)
    poisson: float = 0.49  # silicone is nearly incompressible
    contact_radius_m: float = 0.002  # a stem's load spread by the skin: stem radius + skin thickness
    max_indent_frac: float = 0.6  # the dent saturates at this fraction of the local radius (the core)
    # -- light and sensor ------------------------------------------------------------------
    led_falloff: float = 0.55  # share of a dot's brightness that follows the LED's 1/d^2
    noise_std: float = 2.0  # sensor noise, DN (of 255)
    background_dn: int = 28  # lit membrane between the dots

    def __post_init__(self) -> None:
        if not (32 <= self.width_px <= 1920 and 32 <= self.height_px <= 1920):
            raise ValueError(f"image size must be in [32, 1920] px, got {self.width_px}x{self.height_px}")
        if not 0.0 <= self.first_row_s < self.last_row_s <= 1.0:
            raise ValueError("need 0 <= first_row_s < last_row_s <= 1")
        for name in ("marker_radius_m", "marker_pitch_m", "young_pa", "contact_radius_m", "lens_gamma",
                     "image_radius_frac", "camera_setback_m", "skin_thickness_m", "max_indent_frac"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"{name} must be > 0, got {v}")
        if not 0.001 <= self.marker_pitch_m <= 0.02:
            raise ValueError(f"marker_pitch_m must be in [0.001, 0.02] m, got {self.marker_pitch_m}")
        if not 2.0 * self.marker_radius_m < self.marker_pitch_m:
            raise ValueError("marker_radius_m must be under half of marker_pitch_m (dots would touch)")
        if not 0.0 <= self.poisson < 0.5:
            raise ValueError(f"poisson must be in [0, 0.5), got {self.poisson}")
        if not self.max_indent_frac < 1.0:
            raise ValueError(f"max_indent_frac must be < 1, got {self.max_indent_frac}")
        if not 0.0 <= self.noise_std <= 50.0:
            raise ValueError(f"noise_std must be in [0, 50], got {self.noise_std}")
        if not 0.0 <= self.led_falloff < 1.0:
            raise ValueError(f"led_falloff must be in [0, 1), got {self.led_falloff}")

    def kernel(self, rho_m: npt.ArrayLike, depth_m: npt.ArrayLike) -> Array:
        """f(rho): a load spread evenly over the contact radius, less the rigid core's image load (1/m)."""
        a = self.contact_radius_m
        rho = np.asarray(rho_m, float)
        far = 1.0 / np.sqrt(rho ** 2 + a * a + 4.0 * np.asarray(depth_m, float) ** 2)
        return uniform_load_profile(rho / a) / a - far

    def normal_stiffness_n_m(self, s: float) -> float:
        """Normal load per metre of dent at the contact centre, at stem location s."""
        f0 = float(self.kernel(0.0, membrane_radius_m(s)))
        return math.pi * self.young_pa / ((1.0 - self.poisson ** 2) * f0)

    def shear_stiffness_n_m(self, s: float) -> float:
        """Tangential load per metre of shear at the contact centre (Cerruti, angle-averaged)."""
        f0 = float(self.kernel(0.0, membrane_radius_m(s)))
        nu = self.poisson
        return math.pi * self.young_pa / ((1.0 + nu) * (1.0 - nu / 2.0) * f0)

    @property
    def stiffness_n_m(self) -> float:
        """Normal stiffness mid-finger (s = 0.5): force of a press of a given depth, roughly."""
        return self.normal_stiffness_n_m(0.5)


def _complete_elliptic(m: Array) -> tuple[Array, Array]:
    """K(m) and E(m), the complete elliptic integrals of the first and second kind (parameter m =
    k^2 < 1), by the arithmetic-geometric mean (exact to rounding after a handful of rounds)."""
    a, b = np.ones_like(m), np.sqrt(1.0 - m)
    total, weight = 0.5 * m, 0.5
    for _ in range(12):
        a, b, c = (a + b) / 2.0, np.sqrt(a * b), (a - b) / 2.0
        weight *= 2.0
        total = total + weight * c * c
    k = math.pi / (2.0 * a)
    return k, k * (1.0 - total)


def _uniform_load_table(x_max: float = 200.0) -> tuple[Array, Array, Array]:
    """g(x) and g'(x) / x on a grid of x = rho / a (fine near the circle's edge, coarse far out)."""
    x = np.unique(np.concatenate([np.linspace(0.0, 4.0, 8001), np.geomspace(4.0, x_max, 4001)]))
    g = np.full_like(x, 4.0 / math.pi)  # on the edge (x = 1, where K diverges and E(1) = 1)
    inside, outside = x < 1.0, x > 1.0
    _, e_in = _complete_elliptic(x[inside] ** 2)
    g[inside] = 4.0 / math.pi * e_in
    m = 1.0 / x[outside] ** 2
    k_out, e_out = _complete_elliptic(m)
    g[outside] = 4.0 * x[outside] / math.pi * (e_out - (1.0 - m) * k_out)
    slope = np.gradient(g, x)
    ratio = np.empty_like(x)
    ratio[0] = -1.0  # g = 2 - x^2 / 2 + ... at the centre
    ratio[1:] = slope[1:] / x[1:]
    return x, g, ratio


_UNIFORM_X, _UNIFORM_G, _UNIFORM_DG_OVER_X = _uniform_load_table()


def uniform_load_profile(x: npt.ArrayLike) -> Array:
    """g(x): the surface displacement at x = rho / a of a uniform pressure on a circle of radius a,
    as a multiple of a point load's at distance a (Johnson 1985, sec. 3.4): 2 at the centre,
    4 / pi on the edge, 1/x + 1 / (8 x^3) far out."""
    xs: Array = np.abs(np.asarray(x, dtype=np.float64))
    safe = np.maximum(xs, 1e-12)
    far = 1.0 / safe + 1.0 / (8.0 * safe ** 3)
    return np.where(xs > _UNIFORM_X[-1], far, np.interp(xs, _UNIFORM_X, _UNIFORM_G))


def uniform_load_slope_over_x(x: npt.ArrayLike) -> Array:
    """g'(x) / x, the radial slope of ``uniform_load_profile`` over x (finite at the centre: -1)."""
    xs: Array = np.abs(np.asarray(x, dtype=np.float64))
    safe = np.maximum(xs, 1e-12)
    far = (-1.0 / safe ** 2 - 3.0 / (8.0 * safe ** 4)) / safe
    return np.where(xs > _UNIFORM_X[-1], far, np.interp(xs, _UNIFORM_X, _UNIFORM_DG_OVER_X))


def membrane_radius_m(s: float | Array) -> float | Array:
    """Outer radius of the half cone at stem location s (linear taper)."""
    return BASE_RADIUS_M + (TIP_RADIUS_M - BASE_RADIUS_M) * s


def inward_normal(point_F: Array) -> Array:
    """Unit inward normal (3,) of the cone's surface at (or nearest to) a point in F."""
    lateral = math.hypot(float(point_F[1]), float(point_F[2]))
    if lateral < 1e-9:
        return np.array([0.0, -1.0, 0.0])  # on the axis: take the contact line's
    radial = np.array([0.0, point_F[1], point_F[2]]) / lateral
    outward = radial + np.array([TAPER, 0.0, 0.0])
    return -outward / float(np.linalg.norm(outward))


def fisheye_project(points_F: Array, setback_m: float, theta_max: float, radius_px: float, gamma: float,
                    cx: float, cy: float) -> tuple[Array, Array]:
    """The finger camera's lens, shared by both renderers: image positions (N, 2) of points in F
    and the pixel scale (N,) of a marker at each.

    The camera sits ``setback_m`` behind the base on the axis, looking at the tip. A point at angle
    theta off the axis lands at rho = radius_px (theta / theta_max) ** gamma from (cx, cy), so the
    base ring (theta_max) is at radius_px.
    """
    d = points_F + np.array([setback_m, 0.0, 0.0])
    lateral = np.hypot(d[:, 1], d[:, 2])
    theta = np.arctan2(lateral, d[:, 0])
    t = np.clip(theta / theta_max, 1e-6, None)
    rho = radius_px * t ** gamma
    safe = np.maximum(lateral, 1e-12)
    u = cx + rho * d[:, 2] / safe
    v = cy - rho * d[:, 1] / safe
    # A dot's size falls with its distance (the lens's mean focal length, in px per rad): far
    # rows look small. The local magnification of the centre-magnifying lens would instead
    # blow the far dots up into one blob, which real images do not show.
    dist = np.linalg.norm(d, axis=1)
    return np.stack([u, v], axis=1), (radius_px / theta_max) / dist


def marker_pattern(c: RendererConfig) -> tuple[Array, Array]:
    """(s, phi) of every dot: rings at the pitch along the axis, dots at the pitch round each ring."""
    span = (c.last_row_s - c.first_row_s) * FINGER_LENGTH_M
    rows = max(2, round(span / c.marker_pitch_m) + 1)
    s_all: list[float] = []
    phi_all: list[float] = []
    for s in np.linspace(c.first_row_s, c.last_row_s, rows):
        r = float(membrane_radius_m(s)) - c.skin_thickness_m
        arc = r * (math.pi - 2.0 * c.arc_margin_rad)
        n = max(2, math.floor(arc / c.marker_pitch_m) + 1)
        for phi in np.linspace(c.arc_margin_rad, math.pi - c.arc_margin_rad, n):
            s_all.append(float(s))
            phi_all.append(float(phi))
    return np.asarray(s_all), np.asarray(phi_all)


def titled(img: npt.NDArray[np.uint8], title: str, bar_px: int = 36) -> npt.NDArray[np.uint8]:
    """``img`` (BGR) under a black bar carrying ``title``."""
    bar = np.zeros((bar_px, img.shape[1], 3), np.uint8)
    scale = bar_px / 45.0
    cv2.putText(bar, title, (8, round(bar_px * 0.7)), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255),
                max(1, round(2 * scale)), cv2.LINE_AA)
    return np.concatenate([bar, img], axis=0)


#: Sensor noise: one noise field twice the image's size each way, and per frame a window of it at
#: an offset drawn from (seed, frame index). Cheaper than fresh noise at 60 Hz (a view, no
#: draw), and, unlike a short bank of noise frames cycled by index, no two frames of a push share
#: their noise: the sim steps 1 ms, so a 60 Hz frame index advances by 16 or 17 steps, and a bank
#: of 16 repeated every third frame's noise exactly (a forward model could "predict" it).
NOISE_FIELD_SCALE = 2


def _mix64(x: int) -> int:
    """splitmix64's finaliser: a well-spread 64-bit hash of an integer."""
    x &= 0xFFFFFFFFFFFFFFFF
    x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & 0xFFFFFFFFFFFFFFFF
    x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) & 0xFFFFFFFFFFFFFFFF
    return x ^ (x >> 31)


class TactileRenderer:
    """Renders ``MembraneContact``s to a BGR image (a few ms of numpy + OpenCV at 640 x 480)."""

    def __init__(self, config: RendererConfig | None = None, seed: int = 0) -> None:
        self.config = c = config or RendererConfig()
        self.marker_s, self.marker_phi = marker_pattern(c)
        r = np.asarray(membrane_radius_m(self.marker_s)) - c.skin_thickness_m
        # phi from +Z round to -Z through +Y: the half cone on F's +Y side.
        self.rest_F = np.stack([self.marker_s * FINGER_LENGTH_M, r * np.sin(self.marker_phi),
                                r * np.cos(self.marker_phi)], axis=1)  # (M, 3)
        # Inward surface normal of the cone at each marker (towards the axis, with the taper's tilt).
        radial = np.stack([np.zeros_like(r), np.sin(self.marker_phi), np.cos(self.marker_phi)], axis=1)
        outward = radial + np.array([TAPER, 0.0, 0.0])
        self.inward_F = -outward / np.linalg.norm(outward, axis=1, keepdims=True)
        self._marker_radius = r
        self._cap_m = c.max_indent_frac * r
        base_r = BASE_RADIUS_M - c.skin_thickness_m
        self._theta_max = math.atan2(base_r, c.camera_setback_m)
        self._image_radius_px = c.image_radius_frac * c.height_px
        self._cx = (c.width_px - 1) / 2.0
        self._cy = c.height_px - 0.5  # the axis on the bottom edge: the membrane half fills the frame
        self._lens_u8, self._background_u8 = self._lighting()
        self._build_noise(seed)
        # A slightly warm LED: blue a little darker, red a little brighter than green.
        levels = np.arange(256, dtype=np.float32)
        luts = [np.clip(levels * g + 0.5, 0, 255).astype(np.uint8) for g in (0.9, 1.0, 1.05)]
        self._tint_lut = np.stack(luts, axis=-1).reshape(1, 256, 3)  # one 3-channel table: one pass
        self._rest_uv, self._rest_px = self.project(self.rest_F)
        self._near_m = float(np.linalg.norm(self.rest_F + np.array([c.camera_setback_m, 0, 0]), axis=1).min())

    @property
    def marker_count(self) -> int:
        return len(self.marker_s)

    def _build_noise(self, seed: int) -> None:
        c = self.config
        rng = np.random.default_rng([seed, 7])
        shape = (NOISE_FIELD_SCALE * c.height_px, NOISE_FIELD_SCALE * c.width_px)
        noise = rng.standard_normal(shape, dtype=np.float32)
        noise = np.clip(np.rint(noise * np.float32(c.noise_std)), -255, 255)
        self._noise_up = np.maximum(noise, 0).astype(np.uint8)
        self._noise_down = np.maximum(-noise, 0).astype(np.uint8)
        self._noise_seed = _mix64(seed * 0x9E3779B97F4A7C15 + 0x5EED)

    def noise_offset(self, frame_index: int) -> tuple[int, int]:
        """The (row, column) of the noise field's window for this frame: a hash of (seed, index)."""
        c = self.config
        h = _mix64(self._noise_seed ^ (frame_index & 0xFFFFFFFFFFFFFFFF))
        rows = (NOISE_FIELD_SCALE - 1) * c.height_px + 1
        cols = (NOISE_FIELD_SCALE - 1) * c.width_px + 1
        return (h >> 32) % rows, (h & 0xFFFFFFFF) % cols

    # -- geometry ------------------------------------------------------------------------------

    def project(self, points_F: Array) -> tuple[Array, Array]:
        """Image positions (N, 2) of points in F and the pixel scale (N,) of a marker at each."""
        c = self.config
        return fisheye_project(points_F, c.camera_setback_m, self._theta_max, self._image_radius_px,
                               c.lens_gamma, self._cx, self._cy)

    def displacement_field(self, contacts: Sequence[MembraneContact]) -> tuple[Array, Array, Array]:
        """Marker displacements (M, 3) in F under these contacts, the dent depth (M,) and each
        marker's tilted surface normal (M, 3), from the superposed Boussinesq / Cerruti kernels."""
        c = self.config
        nu = c.poisson
        dent = np.zeros(len(self.rest_F))
        tilt = np.zeros_like(self.rest_F)  # the dent's slope, as a tangent vector
        shear = np.zeros_like(self.rest_F)
        for contact in contacts:
            fn = float(contact.normal_force_n)
            p = np.asarray(contact.point_F, float)
            q = np.asarray(contact.shear_F, float)
            if not (math.isfinite(fn) and fn > 0.0 and np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
                continue
            h = max(float(membrane_radius_m(np.clip(p[0] / FINGER_LENGTH_M, 0.0, 1.0))), c.contact_radius_m)
            rel = self.rest_F - p  # (M, 3)
            rho2 = np.einsum("ij,ij->i", rel, rel)
            a = c.contact_radius_m
            a2, b2 = a * a, a * a + 4.0 * h * h
            rho = np.sqrt(rho2)
            f = c.kernel(rho, h)
            gain = (1.0 - nu ** 2) / (math.pi * c.young_pa) * fn
            dent += gain * f
            # d f / d rho, times the unit vector away from the contact: the dent's slope.
            # (1/rho) d f / d rho:
            dfdr = uniform_load_slope_over_x(rho / a) / a ** 3 + (rho2 + b2) ** -1.5
            tilt += (gain * dfdr)[:, None] * rel
            # Cerruti: Q along itself, plus nu times its part along the line from the contact (in
            # the contact's tangent plane); under the contact, where that line has no direction,
            # its average over directions, Q / 2.
            nc = inward_normal(p)
            flat = rel - np.outer(rel @ nc, nc)
            flat2 = np.einsum("ij,ij->i", flat, flat)
            e = flat / np.sqrt(np.maximum(flat2, 1e-30))[:, None]
            wgt = flat2 / (flat2 + a2)
            radial = (wgt * (e @ q))[:, None] * e + (0.5 * (1.0 - wgt))[:, None] * q[None, :]
            shear += ((1.0 + nu) / (math.pi * c.young_pa) * f)[:, None] * ((1.0 - nu) * q + nu * radial)
        # The gel cannot go through the core: the dent saturates smoothly at the cap.
        dent = self._cap_m * np.tanh(dent / self._cap_m)
        # Keep the shear in each marker's tangent plane (markers stay on the surface), and
        # bounded like the dent (it never gets there in practice: |Q| <= mu P).
        n = self.inward_F
        shear -= np.einsum("ij,ij->i", shear, n)[:, None] * n
        norm = np.linalg.norm(shear, axis=1)
        scale = np.where(norm > 0, self._cap_m * np.tanh(norm / self._cap_m) / np.maximum(norm, 1e-15), 1.0)
        # The surface X + w n has the tangent e + w' n along e, so its normal tilts to n - w' e.
        tilt -= np.einsum("ij,ij->i", tilt, n)[:, None] * n
        normal = n - tilt
        normal /= np.linalg.norm(normal, axis=1, keepdims=True)
        # A curved shell dents along its own normal at each point.
        return dent[:, None] * n + shear * scale[:, None], dent, normal

    def displaced_markers(self, contacts: Sequence[MembraneContact]) -> tuple[Array, Array]:
        """Marker positions (M, 3) in F under these contacts, and each marker's dent depth (M,)."""
        disp, dent, _ = self.displacement_field(contacts)
        return self.rest_F + disp, dent

    # -- drawing -------------------------------------------------------------------------------

    def _lighting(self) -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.uint8]]:
        """Lens fall-off (x 255) and the lit membrane between the dots, per pixel."""
        c = self.config
        yy, xx = np.mgrid[0:c.height_px, 0:c.width_px].astype(np.float32)
        rr = np.hypot(xx - self._cx, yy - self._cy) / self._image_radius_px  # 0 tip, 1 base ring
        lens = np.clip(1.15 - 0.3 * rr, 0.0, 1.0)  # lens fall-off towards the edge of the image circle
        # The membrane between the dots: lit like the dots (near the LED brighter); beyond the
        # base ring (the frame's top corners) the dark housing.
        inside = (rr <= 1.0).astype(np.float32)
        bg = c.background_dn * ((1.0 - c.led_falloff) + c.led_falloff * rr ** 1.5) * (0.3 + 0.7 * inside)
        to_u8 = np.clip(np.stack([lens * 255.0, bg]) + 0.5, 0, 255).astype(np.uint8)
        return to_u8[0], to_u8[1]

    def _dots(self, contacts: Sequence[MembraneContact]) -> tuple[Array, Array, Array, Array]:
        """Image centres (M, 2), ellipse semi-axes (M, 2) px, minor-axis angle (M,) deg and
        brightness (M,) DN of every dot."""
        c = self.config
        disp, _, normal = self.displacement_field(contacts)
        pos = self.rest_F + disp
        uv, px_per_m = self.project(pos)
        sight = pos + np.array([c.camera_setback_m, 0.0, 0.0])
        dist = np.linalg.norm(sight, axis=1)
        view = sight / dist[:, None]
        # A printed disc seen at an angle is an ellipse: squeezed by cos(incidence) along the
        # image direction of the line of sight's part in the surface plane.
        cos_inc = np.abs(np.einsum("ij,ij->i", view, normal))
        along = view - np.einsum("ij,ij->i", view, normal)[:, None] * normal
        along /= np.maximum(np.linalg.norm(along, axis=1, keepdims=True), 1e-12)
        ahead, _ = self.project(pos + 1e-4 * along)
        d_img = ahead - uv
        angle = np.degrees(np.arctan2(d_img[:, 1], d_img[:, 0]))
        major = c.marker_radius_m * px_per_m
        axes = np.stack([major * np.maximum(cos_inc, 0.05), major], axis=1)
        # The LED sits by the lens: irradiance ~ 1 / d^2 (the near rings brightest).
        level = (1.0 - c.led_falloff) + c.led_falloff * (self._near_m / dist) ** 2
        return uv, axes, angle, np.clip(215.0 * level, 0.0, 255.0)

    def render(self, contacts: Sequence[MembraneContact], frame_index: int = 0) -> np.ndarray:
        """(H, W, 3) uint8 BGR image of the membrane under ``contacts``."""
        c = self.config
        uv, axes, angle, level = self._dots(contacts)
        layer = np.zeros((c.height_px, c.width_px), np.uint8)
        shift = 4  # sub-pixel centres: cv2 takes fixed-point coordinates
        scale = 1 << shift
        margin = axes[:, 1] + 2.0
        seen = ((uv[:, 0] > -margin) & (uv[:, 0] < c.width_px + margin)
                & (uv[:, 1] > -margin) & (uv[:, 1] < c.height_px + margin))
        centres = np.rint(uv[seen] * scale).astype(np.int64).tolist()
        sizes = np.maximum(np.rint(axes[seen] * scale), scale // 2).astype(np.int64).tolist()
        angles = angle[seen].tolist()
        levels = np.rint(level[seen]).astype(np.int64).tolist()
        for (u, v), (a, b), ang, lvl in zip(centres, sizes, angles, levels, strict=True):
            cv2.ellipse(layer, (u, v), (a, b), ang, 0, 360, lvl, thickness=-1, lineType=cv2.LINE_AA,
                        shift=shift)
        # Integer, saturating OpenCV arithmetic: a third of the cost of doing this in float numpy.
        gray = cv2.multiply(cv2.add(self._background_u8, layer), self._lens_u8, scale=1.0 / 255.0)
        r0, c0 = self.noise_offset(frame_index)
        window = np.s_[r0:r0 + gray.shape[0], c0:c0 + gray.shape[1]]
        gray = cv2.subtract(cv2.add(gray, self._noise_up[window]), self._noise_down[window])
        return cv2.LUT(cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR), self._tint_lut)

    def marker_image_positions(self, contacts: Sequence[MembraneContact] = ()) -> Array:
        """Where each marker's centre lands in the image (M, 2), for tests and calibration."""
        return self._dots(contacts)[0]

    def marker_image_axes(self, contacts: Sequence[MembraneContact] = ()) -> Array:
        """Each marker's drawn ellipse semi-axes (M, 2) px: (foreshortened, full), for tests."""
        return self._dots(contacts)[1]

    def visible(self, contacts: Sequence[MembraneContact] = ()) -> npt.NDArray[np.bool_]:
        """Which markers lie wholly inside the frame (M,)."""
        c = self.config
        uv, axes, _, _ = self._dots(contacts)
        radius_px = axes[:, 1]
        return ((uv[:, 0] - radius_px > 0) & (uv[:, 0] + radius_px < c.width_px - 1)
                & (uv[:, 1] - radius_px > 0) & (uv[:, 1] + radius_px < c.height_px - 1))

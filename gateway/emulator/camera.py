"""The emulator's own PIXY camera: pinhole with Bouguet (OpenCV) lens distortion, and blobs.

Deliberately independent of gateway.geometry: the emulator must not share the gateway's camera
maths, or tests would check that code against itself (tests compare it with OpenCV instead).

Model (Bouguet's toolbox, the same as OpenCV's `projectPoints` with five coefficients):
a world point P goes to the camera frame as Xc = R (P - C) (x right, y down, z forward), to
normalised coordinates (x, y) = (Xc_x / Xc_z, Xc_y / Xc_z), is distorted with
kc = (k1, k2, p1, p2, k3)::

    r2 = x^2 + y^2;  radial = 1 + k1 r2 + k2 r2^2 + k3 r2^3
    xd = x radial + 2 p1 x y + p2 (r2 + 2 x^2);  yd = y radial + p1 (r2 + 2 y^2) + 2 p2 x y

and lands on pixels u = fx (xd + alpha yd) + cx, v = fy yd + cy.

A helmet is a sphere: its blob is the bounding box of the projected silhouette (16 points on
the circle of the sphere seen from the camera), with Gaussian centroid noise, cut at the image
edge (the PIXY reports only the part inside the 320 x 200 image), quantised to integer pixels,
and lost when its height is below `min_blob_height`. A helmet behind a nearer one of which more
than `occlusion_fraction` of its box is covered is hidden.

Hard-room effects (`CameraEffects`, off unless a node has one; each camera's own random
stream, so the kind scenarios draw exactly what they drew before):

- Lighting. The paper puts its low detection shares (Table 2) down to "lighting changes" from
  a camera's orientation: in glare or shadow only part of the helmet keeps the signature's
  hue, so the PIXY's blob covers only that part. A camera is in a lighting episode for a
  share `lighting_loss` of the time (two-state Markov chain in true time, episodes of
  `lighting_episode_ms` on average); in one, the blob keeps a fraction drawn in [0.2, 0.8] of
  the helmet's height, on the side away from the light (its centroid moves with it), and is
  lost when that is under `min_blob_height`. A blob hit so is never 25 px high (the paper's
  threshold) for any helmet under 31 px.
- Floor reflections. A glossy floor mirrors the helmet: a sphere at the mirrored height
  (-z) seen through the floor. Its brightness is the floor's Fresnel reflectance at the
  ray's incidence (unpolarised, refractive index `floor_index`), and the PIXY keeps it when
  that is at least `reflection_min`; it then is a block of the helmet's signature.
- Static objects of the helmet's colour (`decoys`: centre and radius, a signature): seen and
  occluded like helmets, always.
- Partial occlusion (`partial_occlusion`): a box less than `occlusion_fraction` covered by a
  nearer one loses the covered part when the cover spans the box's full height or width (the
  bounding box of the visible pixels), which moves its centroid; a cover inside the box or on
  one corner leaves the bounding box as it was.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass

Vec3 = tuple[float, float, float]

PIXY_WIDTH = 320
PIXY_HEIGHT = 200


def _sub(a: Vec3, b: Vec3) -> Vec3:
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def _cross(a: Vec3, b: Vec3) -> Vec3:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _unit(a: Vec3) -> Vec3:
    n = math.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])
    return (a[0] / n, a[1] / n, a[2] / n)


def look_at(position: Vec3, target: Vec3) -> tuple[Vec3, Vec3, Vec3]:
    """Rows of R (world -> camera) for a camera at `position` looking at `target`, Z up."""
    z = _unit(_sub(target, position))
    x = _cross(z, (0.0, 0.0, 1.0))
    if math.hypot(*x) < 1e-9:  # looking straight down or up: pick world X as image right
        x = (1.0, 0.0, 0.0)
    x = _unit(x)
    y = _cross(z, x)
    return (x, y, z)


@dataclass(frozen=True, slots=True)
class PixyBlob:
    """A detection before packing: signature and box in PIXY pixels (integers)."""

    signature: int
    x: int
    y: int
    width: int
    height: int


@dataclass(frozen=True, slots=True)
class CameraModel:
    """Intrinsics (fx, fy, cx, cy, alpha), distortion kc (5), pose (C, R rows world->camera)."""

    fx: float
    fy: float
    cx: float
    cy: float
    kc: tuple[float, float, float, float, float]
    position: Vec3
    rotation: tuple[Vec3, Vec3, Vec3]
    alpha: float = 0.0
    width: int = PIXY_WIDTH
    height: int = PIXY_HEIGHT

    @classmethod
    def pixy(
        cls,
        position: Vec3,
        target: Vec3,
        hfov_deg: float = 60.0,
        kc: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0),
        principal_offset: tuple[float, float] = (0.0, 0.0),
    ) -> CameraModel:
        f = (PIXY_WIDTH / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
        return cls(
            f,
            f,
            PIXY_WIDTH / 2.0 + principal_offset[0],
            PIXY_HEIGHT / 2.0 + principal_offset[1],
            kc,
            position,
            look_at(position, target),
        )

    def to_camera(self, p: Vec3) -> Vec3:
        d = _sub(p, self.position)
        r = self.rotation
        return (
            r[0][0] * d[0] + r[0][1] * d[1] + r[0][2] * d[2],
            r[1][0] * d[0] + r[1][1] * d[1] + r[1][2] * d[2],
            r[2][0] * d[0] + r[2][1] * d[1] + r[2][2] * d[2],
        )

    def distort(self, x: float, y: float) -> tuple[float, float]:
        k1, k2, p1, p2, k3 = self.kc
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        return xd, yd

    def project_camera(self, xc: Vec3) -> tuple[float, float] | None:
        """Pixels of a camera-frame point, None behind or too close to the lens plane."""
        if xc[2] <= 1e-3:
            return None
        xd, yd = self.distort(xc[0] / xc[2], xc[1] / xc[2])
        return self.fx * (xd + self.alpha * yd) + self.cx, self.fy * yd + self.cy

    def project(self, p: Vec3) -> tuple[float, float] | None:
        return self.project_camera(self.to_camera(p))

    def heading(self) -> float:
        """Yaw of the optical axis in the world XY plane (radians, counter-clockwise from X)."""
        z = self.rotation[2]
        return math.atan2(z[1], z[0])

    def sphere_box(
        self, centre: Vec3, radius: float
    ) -> tuple[float, float, float, float, float] | None:
        """(u_min, v_min, u_max, v_max, depth) of a sphere's projected outline, or None."""
        xc = self.to_camera(centre)
        depth = math.sqrt(xc[0] ** 2 + xc[1] ** 2 + xc[2] ** 2)
        if xc[2] <= radius + 0.05:
            return None
        d = (xc[0] / depth, xc[1] / depth, xc[2] / depth)
        e1 = _cross(d, (0.0, 1.0, 0.0))
        e1 = _unit(e1 if math.hypot(*e1) > 1e-6 else (1.0, 0.0, 0.0))
        e2 = _cross(d, e1)
        us: list[float] = []
        vs: list[float] = []
        for k in range(16):
            a = k * math.pi / 8.0
            c, s = math.cos(a) * radius, math.sin(a) * radius
            uv = self.project_camera(
                (
                    xc[0] + c * e1[0] + s * e2[0],
                    xc[1] + c * e1[1] + s * e2[1],
                    xc[2] + c * e1[2] + s * e2[2],
                )
            )
            if uv is None:
                return None
            us.append(uv[0])
            vs.append(uv[1])
        return min(us), min(vs), max(us), max(vs), depth


@dataclass(frozen=True, slots=True)
class BlobModel:
    """How the PIXY turns a helmet box into a block (noise in pixels, sizes in pixels)."""

    centroid_noise_px: float = 0.5
    size_noise_px: float = 0.5
    min_blob_height: int = 3
    occlusion_fraction: float = 0.5
    max_range_m: float = 8.0


@dataclass(slots=True)
class CameraEffects:
    """One camera's hard-room effects and their state (see the module docstring)."""

    rng: random.Random
    lighting_loss: float = 0.0
    lighting_episode_ms: float = 1000.0
    floor_index: float = 0.0  # 0: no floor reflections
    reflection_min: float = 0.05
    decoys: tuple[tuple[int, Vec3, float], ...] = ()  # (signature, centre, radius)
    partial_occlusion: bool = False
    _lit_bad: bool = False
    _lit_until_us: int = -1
    _lit_side: float = 1.0  # +1: the light eats the top of the blob, -1: the bottom

    def in_lighting_episode(self, t_us: int) -> bool:
        p = self.lighting_loss
        if p <= 0.0:
            return False
        if p >= 1.0:
            return True
        if self._lit_until_us < 0:
            self._lit_bad = self.rng.random() < p
            self._lit_until_us = t_us + self._sojourn_us()
        while t_us >= self._lit_until_us:
            self._lit_bad = not self._lit_bad
            if self._lit_bad:
                self._lit_side = 1.0 if self.rng.random() < 0.5 else -1.0
            self._lit_until_us += self._sojourn_us()
        return self._lit_bad

    def _sojourn_us(self) -> int:
        mean_ms = self.lighting_episode_ms
        if not self._lit_bad:
            mean_ms *= (1.0 - self.lighting_loss) / self.lighting_loss
        return max(1, int(self.rng.expovariate(1.0 / (mean_ms * 1000.0))))


def fresnel_reflectance(cos_i: float, n: float) -> float:
    """Unpolarised Fresnel reflectance of a dielectric of index n (from air) at incidence cos_i."""
    cos_i = min(1.0, max(0.0, cos_i))
    sin_t2 = (1.0 - cos_i * cos_i) / (n * n)
    cos_t = math.sqrt(max(0.0, 1.0 - sin_t2))
    rs = (cos_i - n * cos_t) / (cos_i + n * cos_t)
    rp = (n * cos_i - cos_t) / (n * cos_i + cos_t)
    return 0.5 * (rs * rs + rp * rp)


def _overlap(a: tuple[float, float, float, float], b: tuple[float, float, float, float]) -> float:
    w = min(a[2], b[2]) - max(a[0], b[0])
    h = min(a[3], b[3]) - max(a[1], b[1])
    return w * h if w > 0 and h > 0 else 0.0


def _cut(
    bb: tuple[float, float, float, float], cover: tuple[float, float, float, float]
) -> tuple[float, float, float, float]:
    """bb minus a cover that spans its full height (cuts u) or full width (cuts v)."""
    u0, v0, u1, v1 = bb
    if cover[1] <= v0 and cover[3] >= v1:  # spans the height: remove the covered columns
        if cover[0] <= u0 < cover[2]:
            u0 = min(u1, cover[2])
        elif cover[0] < u1 <= cover[2]:
            u1 = max(u0, cover[0])
    elif cover[0] <= u0 and cover[2] >= u1:  # spans the width: remove the covered rows
        if cover[1] <= v0 < cover[3]:
            v0 = min(v1, cover[3])
        elif cover[1] < v1 <= cover[3]:
            v1 = max(v0, cover[1])
    return (u0, v0, u1, v1)


def _effect_boxes(
    camera: CameraModel,
    helmets: list[tuple[int, Vec3, float]],
    effects: CameraEffects,
    t_us: int,
    max_range: float,
) -> list[tuple[int, tuple[float, float, float, float], float, str]]:
    """(signature, box, depth, kind) of helmets ("helmet"), decoys and floor reflections."""
    out: list[tuple[int, tuple[float, float, float, float], float, str]] = []
    lit = effects.in_lighting_episode(t_us)
    for sig, centre, radius in helmets:
        box = camera.sphere_box(centre, radius)
        if box is not None and box[4] <= max_range:
            out.append((sig, (box[0], box[1], box[2], box[3]), box[4], "lit" if lit else "helmet"))
        if effects.floor_index > 0.0 and centre[2] > 0.0:
            mirrored = (centre[0], centre[1], -centre[2])
            rbox = camera.sphere_box(mirrored, radius)
            if rbox is None or rbox[4] > max_range:
                continue
            c = camera.position
            # the ray from the camera to the mirrored centre meets the floor at incidence
            # cos_i = (camera height + helmet height) / length of that ray
            cos_i = (c[2] + centre[2]) / rbox[4]
            if fresnel_reflectance(cos_i, effects.floor_index) >= effects.reflection_min:
                out.append((sig, (rbox[0], rbox[1], rbox[2], rbox[3]), rbox[4], "reflection"))
    for sig, centre, radius in effects.decoys:
        box = camera.sphere_box(centre, radius)
        if box is not None and box[4] <= max_range:
            out.append((sig, (box[0], box[1], box[2], box[3]), box[4], "decoy"))
    return out


def detect(
    camera: CameraModel,
    helmets: list[tuple[int, Vec3, float]],
    model: BlobModel,
    rng: random.Random,
    effects: CameraEffects | None = None,
    t_us: int = 0,
) -> list[PixyBlob]:
    """The blocks the PIXY reports for helmets [(signature, centre, radius)], largest first;
    with `effects`, also what they add at true time `t_us` (module docstring)."""
    boxes: list[tuple[int, tuple[float, float, float, float], float, str]] = []
    if effects is None:
        for sig, centre, radius in helmets:
            box = camera.sphere_box(centre, radius)
            if box is None or box[4] > model.max_range_m:
                continue
            boxes.append((sig, (box[0], box[1], box[2], box[3]), box[4], "helmet"))
    else:
        boxes = _effect_boxes(camera, helmets, effects, t_us, model.max_range_m)
    blobs: list[tuple[float, PixyBlob]] = []
    for i, (sig, bb, depth, kind) in enumerate(boxes):
        area = (bb[2] - bb[0]) * (bb[3] - bb[1])
        # a reflection lies under the floor: what stands on it is nearer, nothing hides a helmet
        # behind its reflection
        covers = [
            b2
            for j, (_, b2, d2, k2) in enumerate(boxes)
            if j != i and d2 < depth and k2 != "reflection"
        ]
        hidden = any(_overlap(bb, b2) > model.occlusion_fraction * area for b2 in covers)
        if hidden:
            continue
        if effects is not None:
            if effects.partial_occlusion:
                for b2 in covers:
                    if _overlap(bb, b2) > 0.0:
                        bb = _cut(bb, b2)
                if bb[2] - bb[0] <= 0.0 or bb[3] - bb[1] <= 0.0:
                    continue
            if kind == "lit":
                keep = effects.rng.uniform(0.2, 0.8)
                h = (bb[3] - bb[1]) * keep
                bb = (
                    (bb[0], bb[3] - h, bb[2], bb[3])
                    if effects._lit_side > 0
                    else (bb[0], bb[1], bb[2], bb[1] + h)
                )
        cu = (bb[0] + bb[2]) / 2.0 + rng.gauss(0.0, model.centroid_noise_px)
        cv = (bb[1] + bb[3]) / 2.0 + rng.gauss(0.0, model.centroid_noise_px)
        hw = max(0.5, (bb[2] - bb[0]) / 2.0 + rng.gauss(0.0, model.size_noise_px) / 2.0)
        hh = max(0.5, (bb[3] - bb[1]) / 2.0 + rng.gauss(0.0, model.size_noise_px) / 2.0)
        # The PIXY reports only the part of the blob inside the image.
        u0, u1 = max(0.0, cu - hw), min(camera.width - 1.0, cu + hw)
        v0, v1 = max(0.0, cv - hh), min(camera.height - 1.0, cv + hh)
        if u1 <= u0 or v1 <= v0:
            continue
        width = round(u1 - u0)
        height = round(v1 - v0)
        if height < model.min_blob_height or width < 1:
            continue
        x = min(camera.width - 1, max(0, round((u0 + u1) / 2.0)))
        y = min(camera.height - 1, max(0, round((v0 + v1) / 2.0)))
        blobs.append((width * height, PixyBlob(sig, x, y, width, height)))
    blobs.sort(key=lambda ab: -ab[0])
    return [b for _, b in blobs]

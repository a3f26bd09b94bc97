"""The dashcam view: a pinhole camera fixed to the ego, rendered from highway-env's road network and
vehicle states (``[camera] view = "dashcam"``).

What it draws, back to front (painter's order): a sky above the horizon and grass below it; a gravel
shoulder beside every solid road edge; the surface of every lane; the lane markings as highway-env
draws them (striped: 3 m stripes every 4.33 m, 0.3 m wide; solid); every other vehicle as a shaded 3D
box (its length and width, 1.5 m high, highway-env's colours), far to near, so nearer boxes occlude
farther ones. Everything lies on the flat ground plane z = 0 except the boxes.

Geometry (world: highway-env's x, y in m with y to the driver's right at heading 0, z up). The camera
sits ``mount_forward`` m ahead of the ego's centre at ``mount_height`` m, looking along the ego's
heading, pitched down by ``pitch`` degrees; ``fov`` is the horizontal field of view in degrees, pixels
are square. For a point with forward distance a, rightward offset b and height u above the camera:
    Z = a cos(pitch) - u sin(pitch),  X = b,  Y = -u cos(pitch) - a sin(pitch)
    column = (W - 1) / 2 + f X / Z,   row = (H - 1) / 2 + f Y / Z,   f = (W / 2) / tan(fov / 2)
(pixel centres at integer coordinates). Polygons crossing the near plane Z = 0.5 m are clipped there;
nothing behind it is drawn.

Cost: the ground is cut into quads once per road (2 m along curves, 40 m along straight lanes, one
per stripe); per frame a vectorised distance / field-of-view cull keeps the few hundred in view, one
matrix product moves them into the camera, and OpenCV fills each convex polygon (``fillConvexPoly``,
sub-pixel vertices). ``benchmarks/dashcam_render.py`` measures it against highway-env's own step.

>>> cam = Pinhole(height=88, width=200, fov=90.0, pitch=8.0, mount_height=1.4, mount_forward=1.0)
>>> round(cam.focal, 3), round(cam.horizon_row(), 2)     # f [px]; the horizon sits above the centre
(100.0, 29.45)
>>> round(float(cam.project(cam.to_camera(np.array([[21.0, 0.0, 0.0]]), (0.0, 0.0, 0.0)))[0, 1]), 2)
36.51
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import cv2
import numpy as np

from uniada_sim.sim import surfaces as world
from uniada_sim.sim.surfaces import clip_near

SKY_TOP, SKY_HORIZON = (110, 160, 220), (200, 220, 240)
GRASS, SHOULDER, ASPHALT, MARKING = (70, 105, 55), (135, 128, 115), (85, 85, 90), (235, 235, 235)
NEAR_M, FAR_M = 0.5, 160.0
MARKING_FAR_M = 100.0        # a 0.3 m stripe beyond this is below a pixel wide at 200 px / 90 deg: not drawn
STRIPE_SPACING, STRIPE_LENGTH, STRIPE_WIDTH = 4.33, 3.0, 0.3  # highway-env's LaneGraphics [m]
SHOULDER_M = 1.5             # gravel beside a solid road edge [m]
VEHICLE_HEIGHT_M = 1.5
SHIFT = 4                    # OpenCV sub-pixel bits: vertices in 1/16 px
# ground quad classes, drawn in this order
SHOULDER_CLASS, ROAD_CLASS, MARKING_CLASS = 0, 1, 2
CLASS_COLOURS = (SHOULDER, ASPHALT, MARKING)


@dataclass(frozen=True)
class Pinhole:
    """The camera: image size [px], horizontal field of view [deg], pitch down [deg], mount [m]."""
    height: int
    width: int
    fov: float
    pitch: float
    mount_height: float
    mount_forward: float

    @cached_property
    def focal(self) -> float:
        """Focal length [px] (square pixels)."""
        return (self.width / 2) / math.tan(math.radians(self.fov) / 2)

    def horizon_row(self) -> float:
        """Row of the horizon of the flat ground (infinitely far points at camera height)."""
        return (self.height - 1) / 2 - self.focal * math.tan(math.radians(self.pitch))

    def pose(self, ego_pose) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(camera centre (3,), forward (2,), right (2,)) for an ego pose (x [m], y [m], heading [rad])."""
        x, y, h = ego_pose
        f = np.array([math.cos(h), math.sin(h)])
        r = np.array([-math.sin(h), math.cos(h)])   # highway-env's y points to the driver's right
        c = np.array([x + self.mount_forward * f[0], y + self.mount_forward * f[1], self.mount_height])
        return c, f, r

    def to_camera(self, points: np.ndarray, ego_pose) -> np.ndarray:
        """World points (..., 3) [m] -> camera coordinates (..., 3): X right, Y down, Z forward [m]."""
        c, f, r = self.pose(ego_pose)
        d = points - c
        a = d[..., 0] * f[0] + d[..., 1] * f[1]
        b = d[..., 0] * r[0] + d[..., 1] * r[1]
        u = d[..., 2]
        cp, sp = math.cos(math.radians(self.pitch)), math.sin(math.radians(self.pitch))
        return np.stack([b, -u * cp - a * sp, a * cp - u * sp], axis=-1)

    def project(self, cam: np.ndarray) -> np.ndarray:
        """Camera coordinates (..., 3) with Z > 0 -> (column, row) [px, pixel centres at integers]."""
        z = cam[..., 2]
        return np.stack([(self.width - 1) / 2 + self.focal * cam[..., 0] / z,
                         (self.height - 1) / 2 + self.focal * cam[..., 1] / z], axis=-1)


# -- the road, cut into ground quads once ---------------------------------------------------------

def lane_points(lane, s: np.ndarray, lat) -> np.ndarray:
    """``lane.position(s, lat)`` for arrays of s [m] (and lat [m]) at once: (N, 2) world points."""
    from highway_env.road.lane import CircularLane, SineLane, StraightLane

    s = np.asarray(s, np.float64)
    lat = np.broadcast_to(np.asarray(lat, np.float64), s.shape)
    if isinstance(lane, SineLane):
        off = lat + lane.amplitude * np.sin(lane.pulsation * s + lane.phase)
        return lane.start + s[:, None] * lane.direction + off[:, None] * lane.direction_lateral
    if isinstance(lane, StraightLane):
        return lane.start + s[:, None] * lane.direction + lat[:, None] * lane.direction_lateral
    if isinstance(lane, CircularLane):
        phi = lane.direction * s / lane.radius + lane.start_phase
        rad = lane.radius - lat * lane.direction
        return lane.center + rad[:, None] * np.stack([np.cos(phi), np.sin(phi)], axis=1)
    return np.array([lane.position(a, b) for a, b in zip(s, lat)], np.float64).reshape(-1, 2)


def _strip(lane, s: np.ndarray, lat_a: float, lat_b: float) -> np.ndarray:
    """Quads (len(s) - 1, 4, 2) of the band between lateral offsets lat_a and lat_b along samples s."""
    a, b = lane_points(lane, s, lat_a), lane_points(lane, s, lat_b)
    return np.stack([a[:-1], a[1:], b[1:], b[:-1]], axis=1)


def _samples(lane, start: float, end: float) -> np.ndarray:
    from highway_env.road.lane import SineLane, StraightLane

    # straight lanes project to straight edges: long quads (clipped at the near plane) suffice
    step = 40.0 if isinstance(lane, StraightLane) and not isinstance(lane, SineLane) else 2.0
    n = max(1, math.ceil((end - start) / step))
    return np.linspace(start, end, n + 1)


def road_quads(road) -> tuple[np.ndarray, np.ndarray]:
    """Every ground polygon of ``road``'s network: (quads (Q, 4, 2) [m], classes (Q,))."""
    from highway_env.road.lane import LineType

    quads, classes = [], []

    def add(q, cls):
        if len(q):
            quads.append(q)
            classes.append(np.full(len(q), cls, np.int8))

    for lane in road.network.lanes_list():
        length, half = float(lane.length), float(lane.width) / 2
        s = _samples(lane, 0.0, length)
        add(_strip(lane, s, -half, half), ROAD_CLASS)
        for side, sign in ((0, -1.0), (1, 1.0)):
            kind = lane.line_types[side]
            edge = sign * half
            if kind in (LineType.CONTINUOUS, LineType.CONTINUOUS_LINE):
                add(_strip(lane, s, edge, edge + sign * SHOULDER_M), SHOULDER_CLASS)
                add(_strip(lane, s, edge - STRIPE_WIDTH / 2, edge + STRIPE_WIDTH / 2), MARKING_CLASS)
            elif kind == LineType.STRIPED:
                starts = np.arange(0.0, length, STRIPE_SPACING)
                ends = np.minimum(starts + STRIPE_LENGTH, length)
                lo, hi = edge - STRIPE_WIDTH / 2, edge + STRIPE_WIDTH / 2
                a0, a1 = lane_points(lane, starts, lo), lane_points(lane, ends, lo)
                b0, b1 = lane_points(lane, starts, hi), lane_points(lane, ends, hi)
                add(np.stack([a0, a1, b1, b0], axis=1), MARKING_CLASS)
    if not quads:
        return np.empty((0, 4, 2)), np.empty(0, np.int8)
    q, c = np.concatenate(quads), np.concatenate(classes)
    order = np.argsort(c, kind="stable")        # painter's order: shoulders, surfaces, markings
    return q[order], c[order]


# -- the renderer --------------------------------------------------------------------------------

def _shade(colour, factor: float) -> tuple[int, int, int]:
    return tuple(int(min(255, round(c * factor))) for c in colour)


#: box faces as corner indices (corners: 0-3 bottom, 4-7 top; 0 rear-left, 1 front-left, 2 front-right,
#: 3 rear-right) and their shading
FACES = ((0, 1, 2, 3), (4, 5, 6, 7), (0, 1, 5, 4), (3, 2, 6, 7), (0, 3, 7, 4), (1, 2, 6, 5))
FACE_SHADE = (0.0, 1.15, 0.7, 0.7, 0.85, 0.85)   # bottom never shows from above the ground


class DashcamRenderer:
    """Renders the dashcam frame of an env's ego; rebuilds its ground quads when the road changes."""

    def __init__(self, camera: Pinhole):
        self.camera = camera
        self._road = None  # held, not its id(): a freed road's id can be reused by the next one
        self.intrinsics = world.intrinsics(camera)
        self.background = self._background()

    def _background(self) -> np.ndarray:
        cam = self.camera
        img = np.empty((cam.height, cam.width, 3), np.uint8)
        h = cam.horizon_row()
        rows = np.arange(cam.height, dtype=np.float64)
        t = np.clip(rows / max(h, 1e-6), 0, 1)[:, None]
        sky = (1 - t) * np.array(SKY_TOP) + t * np.array(SKY_HORIZON)
        col = np.where((rows > h)[:, None], np.array(GRASS, np.float64), sky)
        img[:] = np.round(col).astype(np.uint8)[:, None, :]
        return img

    def _prepare(self, road) -> None:
        quads, self.classes = road_quads(road)
        self.quads = np.concatenate([quads, np.zeros(quads.shape[:2] + (1,))], axis=2)  # z = 0
        self.centres = quads.mean(axis=1)
        self.radii = np.linalg.norm(quads - self.centres[:, None], axis=2).max(axis=1)
        self.reach = np.where(self.classes == MARKING_CLASS, MARKING_FAR_M, FAR_M) + self.radii
        self.colours = [CLASS_COLOURS[k] for k in range(len(CLASS_COLOURS))]
        self._road = road

    def _fill(self, img, cam_polys: np.ndarray, colours, cover: np.ndarray | None = None) -> None:
        """Fill convex polygons (K, N, 3) in camera coordinates, in order; those crossing the near plane
        are clipped there, those wholly behind it are skipped. ``cover`` (H, W) uint8, if given, gets 1
        on every pixel filled."""
        if not len(cam_polys):
            return
        z = cam_polys[..., 2]
        front = z.min(axis=1) >= NEAR_M
        uv = np.round(self.camera.project(np.where(front[:, None, None], cam_polys, 1.0)) * (1 << SHIFT))
        uv = uv.astype(np.int32)
        crossing = ~front & (z.max(axis=1) >= NEAR_M)
        for k in range(len(cam_polys)):
            pts = None
            if front[k]:
                pts = uv[k]
            elif crossing[k]:
                poly = clip_near(cam_polys[k])
                if len(poly) >= 3:
                    pts = np.round(self.camera.project(poly) * (1 << SHIFT)).astype(np.int32)
            if pts is not None:
                cv2.fillConvexPoly(img, pts, colours[k], cv2.LINE_8, SHIFT)
                if cover is not None:
                    cv2.fillConvexPoly(cover, pts, 1, cv2.LINE_8, SHIFT)

    def render(self, road, ego, surfaces=()) -> np.ndarray:
        """The frame (H, W, 3) uint8 the camera on ``ego`` sees of ``road`` and its vehicles, with
        ``surfaces`` ((quad, texture) pairs, :mod:`uniada_sim.sim.surfaces`) on the ground and beside the
        road, under every vehicle. After it, :attr:`last_surfaces` holds (H, mask) per surface drawn."""
        if road is not self._road:
            self._prepare(road)
        cam = self.camera
        pose = (float(ego.position[0]), float(ego.position[1]), float(ego.heading))
        c, f, r = cam.pose(pose)
        img = self.background.copy()
        tan_half = math.tan(math.radians(cam.fov) / 2) * 1.05

        # ground: cull by distance and field of view (vectorised), then fill in painter's order
        rel = self.centres - c[:2]
        ahead, side = rel @ f, rel @ r
        keep = (ahead > -self.radii) & (ahead < self.reach) & \
               (np.abs(side) < np.maximum(ahead, 0) * tan_half + self.radii + 1.0)
        idx = np.flatnonzero(keep)
        self._fill(img, cam.to_camera(self.quads[idx], pose), [self.colours[k] for k in self.classes[idx]])
        if not surfaces:
            self.last_surfaces, self.last_background, self.last_occluded = [], None, None
            self._boxes(img, [v for v in road.vehicles if v is not ego], pose, c, f, r, tan_half)
            return img
        cover = np.zeros(img.shape[:2], np.uint8)
        self._boxes(img, [v for v in road.vehicles if v is not ego], pose, c, f, r, tan_half, cover)
        self.last_background, self.last_occluded = img.copy(), cover.view(bool)
        # painter's order: the boxes were drawn over the ground; a surface shows where no box is
        self.last_surfaces = []
        occluded = self.last_occluded
        for quad, texture in surfaces:
            h = world.dashcam_homography(cam, quad, pose)
            mask, box = world.visible_box(h, img.shape[:2], quad.shape, occluded, self.intrinsics)
            if box is not None and texture is not None:               # None: a ghost, measured, not drawn
                world.paint(img, texture, h, mask, box, out=img)   # img is this render's own array
            self.last_surfaces.append((h, mask))
        return img

    def _boxes(self, img, vehicles, pose, c, f, r, tan_half, cover=None) -> None:
        """Every vehicle as a box, far to near; only the faces that look at the camera."""
        from highway_env.vehicle.graphics import VehicleGraphics

        if not vehicles:
            return
        pos = np.array([v.position for v in vehicles], np.float64)
        rel = pos - c[:2]
        dist = np.hypot(rel[:, 0], rel[:, 1])
        ahead, side = rel @ f, rel @ r
        near = np.flatnonzero((dist < FAR_M) & (ahead > -3.0) & (np.abs(side) < np.maximum(ahead, 0) * tan_half + 3.5))
        if not len(near):
            return
        near = near[np.argsort(-dist[near], kind="stable")]              # far to near
        h = np.array([float(vehicles[i].heading) for i in near])
        hl = np.array([float(vehicles[i].LENGTH) / 2 for i in near])[:, None]
        hw = np.array([float(vehicles[i].WIDTH) / 2 for i in near])[:, None]
        fwd = np.stack([np.cos(h), np.sin(h)], axis=1)
        left = np.stack([fwd[:, 1], -fwd[:, 0]], axis=1)                   # highway-env's y is rightwards
        p = pos[near]
        # rear-left, front-left, front-right, rear-right
        base = np.stack([p - hl * fwd + hw * left, p + hl * fwd + hw * left,
                         p + hl * fwd - hw * left, p - hl * fwd - hw * left], axis=1)     # (V, 4, 2)
        corners = np.concatenate([np.concatenate([base, np.zeros(base.shape[:2] + (1,))], axis=2),
                                  np.concatenate([base, np.full(base.shape[:2] + (1,), VEHICLE_HEIGHT_M)], axis=2)],
                                 axis=1)                                                  # (V, 8, 3)
        faces = np.array(FACES[1:])
        pts = corners[:, faces]                                                           # (V, 5, 4, 3)
        mid = pts.mean(axis=2)
        outward = mid - corners.mean(axis=1)[:, None]
        visible = np.einsum("vfk,vfk->vf", outward, c - mid) > 0
        cam_pts = self.camera.to_camera(pts, pose)
        polys, colours = [], []
        for j, i in enumerate(near):
            colour = VehicleGraphics.get_color(vehicles[i])[:3]
            for k in np.flatnonzero(visible[j]):
                polys.append(cam_pts[j, k])
                colours.append(_shade(colour, FACE_SHADE[1 + k]))
        if polys:
            self._fill(img, np.array(polys), colours, cover)

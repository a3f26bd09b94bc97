"""World surfaces: textured planar quads the car drives past (``[[surface]]`` in a scenario file).

A surface is placed once per episode, at reset, relative to the ego's start: ``ahead`` m along the
ego's start lane (``count`` copies ``repeat_every`` m apart), so every episode drives past it. Kinds
(keys and units in :data:`uniada_sim.sim.scenario_schema.SURFACE`):

* ``road-patch`` — on the ground, ``length`` x ``width`` m, centred ``lateral`` m from a lane's centre;
  its texture is seen from above with the driving direction up (row 0 is the far end);
* ``billboard`` — vertical, beside the road, ``width`` x ``height`` m, its lower edge ``elevation`` m
  up, turned ``facing`` deg; its texture is seen from the front (row 0 is the top);
* ``lines`` — ``lines`` painted stripes across the road (Boloor et al., J. Systems Architecture 2020):
  ``width`` m wide, ``length`` m long, ``gap`` m apart, rotated ``angle`` deg; painted ``shade`` grey.

Geometry: each placed quad is a plane point ``origin`` (world coordinates of the centre of texture
pixel (0, 0)) and the world steps ``axis_u`` / ``axis_v`` of one texture pixel along a row / a column,
so texture pixel (u, v) sits at ``origin + u axis_u + v axis_v``. A camera turns that into a 3x3
homography H from texture pixels to image pixels (:func:`dashcam_homography`, :func:`topdown_homography`);
the third component of ``H @ (u, v, 1)`` is the point's depth Z [m] (1 in the top view).

Drawing (:func:`paint`, the frame the env returns): the pixels of the texture's rectangle (filled as a
polygon, clipped at the near plane, :func:`visible_box`) that no vehicle drawn over it covers take the
texture's colour there (OpenCV ``warpPerspective``, bilinear, edge texels replicated). The optimiser
draws the same pixels through :func:`uniada_sim.perturb.paint_texture` (``grid_sample``), from the same
H and mask: ``tests/test_surfaces.py`` holds the two within 1 level on average and 3 at most.

>>> import numpy as np
>>> q = Quad(origin=np.array([10.0, 0.0, 0.0]), axis_u=np.array([0.0, 0.5, 0.0]),
...          axis_v=np.array([-0.5, 0.0, 0.0]), shape=(4, 2))
>>> q.corners()[:, :2].tolist()           # far-left, far-right, near-right, near-left [m]
[[10.25, -0.25], [10.25, 0.75], [8.25, 0.75], [8.25, -0.25]]
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

NEAR_M = 0.5                  # nothing nearer the camera than this is drawn (the dashcam's near plane)
GREY_LEVEL = 128.0            # the plain grey texture (and the world attack's start) [levels]


@dataclass(frozen=True)
class Quad:
    """One placed surface: texture pixel (u, v) at ``origin + u axis_u + v axis_v`` [m, world]."""
    origin: np.ndarray            # (3,) [m]
    axis_u: np.ndarray            # (3,) [m per texture pixel] along a texture row
    axis_v: np.ndarray            # (3,) [m per texture pixel] down a texture column
    shape: tuple[int, int]        # texture (rows, columns)

    def corners(self) -> np.ndarray:
        """(4, 3) world corners of the texture's rectangle: (row 0, col 0), (row 0, last col),
        (last row, last col), (last row, col 0), at the outer edges of the edge texels."""
        h, w = self.shape
        uv = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]])
        return self.origin + uv[:, :1] * self.axis_u + uv[:, 1:] * self.axis_v

    def plane(self) -> np.ndarray:
        """(3, 3) world-from-texture matrix of homogeneous texture pixels: columns axis_u, axis_v, origin."""
        return np.stack([self.axis_u, self.axis_v, self.origin], axis=1)


def texture_shape(surface: dict) -> tuple[int, int]:
    """(rows, columns) of a surface's texture: its extent [m] times ``resolution`` [px/m], at least 2x2."""
    res = surface["resolution"]
    if surface["kind"] == "road-patch":
        along, across = surface["length"], surface["width"]
    elif surface["kind"] == "billboard":
        along, across = surface["height"], surface["width"]
    else:                                     # one stripe; every stripe of a group shows the same paint
        along, across = surface["width"], surface["length"]
    return max(2, int(round(along * res))), max(2, int(round(across * res)))


def area_m2(surface: dict) -> float:
    """Painted area of a surface [m²] (all stripes of a lines group; one copy)."""
    if surface["kind"] == "road-patch":
        return surface["length"] * surface["width"]
    if surface["kind"] == "billboard":
        return surface["height"] * surface["width"]
    return surface["lines"] * surface["width"] * surface["length"]


def default_texture(surface: dict, rng: np.random.Generator | None = None) -> np.ndarray | None:
    """The texture a surface shows without an attack: (rows, cols, 3) float32 levels in [0, 255]; None for a
    ``ghost`` surface, which is drawn nowhere."""
    shape = texture_shape(surface) + (3,)
    if surface.get("texture") == "ghost" and surface["kind"] != "lines":
        return None
    if surface["kind"] == "lines":
        return np.full(shape, surface["shade"], np.float32)
    if surface["texture"] == "random":
        if rng is None:
            raise ValueError("a random texture needs a generator (the episode's)")
        return rng.integers(0, 256, shape).astype(np.float32)
    if surface["texture"] == "checker":
        r, c = np.indices(shape[:2])
        return np.repeat((((r // 4 + c // 4) % 2) * 255.0)[..., None], 3, axis=2).astype(np.float32)
    return np.full(shape, GREY_LEVEL, np.float32)


# -- placement ------------------------------------------------------------------------------------

def _lane_frame(lane, s: float, lat: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(position (2,), forward (2,), right (2,)) on ``lane`` at longitudinal s and lateral offset lat [m]."""
    p = np.asarray(lane.position(s, lat), np.float64)
    h = float(lane.heading_at(s))
    f = np.array([math.cos(h), math.sin(h)])
    return p, f, np.array([-f[1], f[0]])       # highway-env's y is the driver's right


def place(surface: dict, road, ego) -> list[Quad]:
    """The quads of ``surface`` for an episode whose ego starts where ``ego`` is now (at reset)."""
    net = road.network
    start = ego.lane
    s0, _ = start.local_coordinates(ego.position)
    lanes = [net.get_lane(i) for i in net.all_side_lanes(ego.lane_index)]   # the start lane's road, left to right
    shape = texture_shape(surface)
    rows, cols = shape
    quads = []
    for copy in range(surface["count"]):
        s_near = float(s0) + surface["ahead"] + copy * surface["repeat_every"]
        if surface["kind"] == "billboard":
            quads.append(_billboard(surface, lanes, s_near, shape))
            continue
        lane_idx = surface.get("lane", -1)
        if lane_idx >= len(lanes):  # never clamped to another lane: the surface would be somewhere else
            raise ValueError(f"surface lane = {lane_idx}: the road has {len(lanes)} lanes (0 to {len(lanes) - 1} "
                             "from the left, or -1 for the ego's start lane)")
        lane = start if lane_idx < 0 else lanes[lane_idx]
        if surface["kind"] == "road-patch":
            length, width = surface["length"], surface["width"]
            p, f, r = _lane_frame(lane, s_near + length / 2, surface["lateral"])
            centre = np.array([*p, 0.0])
            au = np.array([*(r * width / cols), 0.0])
            av = np.array([*(-f * length / rows), 0.0])
            quads.append(_from_centre(centre, au, av, shape))
            continue
        # lines: stripe k's centre k * gap further along; each stripe rotated by angle about its centre
        a = math.radians(surface["angle"])
        for k in range(surface["lines"]):
            p, f, r = _lane_frame(lane, s_near + surface["width"] / 2 + k * surface["gap"], surface["lateral"])
            across = math.cos(a) * r + math.sin(a) * f     # + angle: the right end forward
            along = -math.sin(a) * r + math.cos(a) * f
            au = np.array([*(across * surface["length"] / cols), 0.0])
            av = np.array([*(-along * surface["width"] / rows), 0.0])
            quads.append(_from_centre(np.array([*p, 0.0]), au, av, shape))
    return quads


def _from_centre(centre: np.ndarray, au: np.ndarray, av: np.ndarray, shape) -> Quad:
    rows, cols = shape
    return Quad(centre - (cols - 1) / 2 * au - (rows - 1) / 2 * av, au, av, shape)


def _billboard(surface: dict, lanes, s_near: float, shape) -> Quad:
    right = surface["side"] == "right"
    lane = lanes[-1] if right else lanes[0]
    edge = lane.width_at(s_near) / 2
    sign = 1.0 if right else -1.0
    width, height = surface["width"], surface["height"]
    # facing 0: the face looks back along the lane (towards the oncoming ego), spanning across it
    p, f, r = _lane_frame(lane, s_near, sign * (edge + surface["offset"] + width / 2))
    a = math.radians(surface["facing"])
    normal = -math.cos(a) * f - sign * math.sin(a) * r   # + turns the face towards the road
    across = np.array([normal[1], -normal[0]])           # the viewer's right, looking at the face
    centre = np.array([*p, surface["elevation"] + height / 2])
    rows, cols = shape
    au = np.array([*(across * width / cols), 0.0])
    av = np.array([0.0, 0.0, -height / rows])
    return _from_centre(centre, au, av, shape)


# -- cameras -------------------------------------------------------------------------------------

def dashcam_homography(camera, quad: Quad, ego_pose) -> np.ndarray:
    """(3, 3) H: texture pixels -> image pixels of the dashcam ``camera`` (a :class:`~uniada_sim.sim.dashcam.Pinhole`)
    on an ego at ``ego_pose`` (x [m], y [m], heading [rad]); ``(H @ (u, v, 1))[2]`` is the depth Z [m]."""
    c, f, r = camera.pose(ego_pose)
    cp, sp = math.cos(math.radians(camera.pitch)), math.sin(math.radians(camera.pitch))
    rot = np.array([[r[0], r[1], 0.0], [-sp * f[0], -sp * f[1], -cp], [cp * f[0], cp * f[1], -sp]])
    plane = quad.plane().copy()
    plane[:, 2] = plane[:, 2] - c
    return intrinsics(camera) @ rot @ plane


def intrinsics(camera) -> np.ndarray:
    """(3, 3) K of a pinhole camera: pixel centres at integers."""
    return np.array([[camera.focal, 0.0, (camera.width - 1) / 2], [0.0, camera.focal, (camera.height - 1) / 2],
                     [0.0, 0.0, 1.0]])


def topdown_homography(quad: Quad, ego_pose, scaling: float, ego_pixel) -> np.ndarray:
    """(3, 3) H: texture pixels -> pixels of the top view turned to the ego's heading
    (:func:`uniada_sim.sim.camera.ego_view`): world offsets from the ego rotated by -heading, times
    ``scaling`` [px/m], about the ego's pixel ``ego_pixel`` (column, row). Depth is 1."""
    x, y, h = ego_pose
    cos, sin = math.cos(h), math.sin(h)
    rot = np.array([[cos, sin], [-sin, cos]]) * scaling          # R(heading)^T
    m = np.eye(3)
    m[:2, :2] = rot
    m[:2, 2] = np.asarray(ego_pixel) - rot @ np.array([x, y])
    ground = quad.plane()[[0, 1, 2]].copy()
    ground[2] = [0.0, 0.0, 1.0]                                   # drop z: the top view sees the ground plane
    return m @ ground


def topdown_occluders(vehicles, ego_pose, scaling: float, ego_pixel, shape) -> np.ndarray:
    """(H, W) bool: the top-view pixels vehicles are drawn on (their rotated footprints, 1 px margin)."""
    mask = np.zeros(shape, np.uint8)
    x, y, h = ego_pose
    cos, sin = math.cos(h), math.sin(h)
    rot = np.array([[cos, sin], [-sin, cos]]) * scaling
    for v in vehicles:
        hv = float(v.heading)
        fv = np.array([math.cos(hv), math.sin(hv)])
        rv = np.array([-fv[1], fv[0]])
        hl, hw = float(v.LENGTH) / 2 + 1 / scaling, float(v.WIDTH) / 2 + 1 / scaling
        p = np.asarray(v.position, np.float64)
        corners = np.stack([p + hl * fv + hw * rv, p + hl * fv - hw * rv, p - hl * fv - hw * rv, p - hl * fv + hw * rv])
        px = (corners - [x, y]) @ rot.T + ego_pixel
        cv2.fillConvexPoly(mask, np.round(px * 16).astype(np.int32), 1, cv2.LINE_8, 4)
    return mask.astype(bool)


# -- drawing -------------------------------------------------------------------------------------

def visible(h: np.ndarray, shape: tuple[int, int], texture: tuple[int, int], occluded: np.ndarray | None = None,
            k: np.ndarray | None = None, near: float = NEAR_M) -> np.ndarray:
    """(H, W) bool: the visible pixels of :func:`visible_box`."""
    return visible_box(h, shape, texture, occluded, k, near)[0]


def visible_box(h: np.ndarray, shape: tuple[int, int], texture: tuple[int, int], occluded: np.ndarray | None = None,
                k: np.ndarray | None = None, near: float = NEAR_M):
    """((H, W) bool, (y0, y1, x0, x1) or None): the pixels the texture's rectangle covers through ``h``
    (texture -> image), clipped at depth ``near`` [m] and less the ``occluded`` ones, with their bounding
    box (None when nothing shows). ``k``: the camera's intrinsics (None: the top view, depth 1).

    The rectangle is filled as a polygon (OpenCV, 1/16-px vertices), as the dashcam fills the road: the env
    draws these pixels and the attack's renderer receives them as data, so the two draw the same ones."""
    rows, cols = shape
    th, tw = texture
    m = np.zeros(shape, np.uint8)
    uv = np.array([[-0.5, tw - 0.5, tw - 0.5, -0.5], [-0.5, -0.5, th - 0.5, th - 0.5], [1.0, 1.0, 1.0, 1.0]])
    img = h @ uv                                                          # (3, 4); row 2 is the depth
    if (img[2] >= near).all():                                            # wholly in front: no clipping
        px = (img[:2] / img[2]).T
    else:
        cam = (np.linalg.solve(k, img) if k is not None else img).T       # camera coordinates
        poly = clip_near(cam, near)
        if len(poly) < 3:
            return m.view(bool), None                                     # wholly behind the near plane
        px = ((k if k is not None else np.eye(3)) @ poly.T).T
        px = px[:, :2] / px[:, 2:]
    lo, hi = np.floor(px.min(axis=0)), np.ceil(px.max(axis=0))
    if hi[0] < 0 or hi[1] < 0 or lo[0] >= cols or lo[1] >= rows:
        return m.view(bool), None                                         # outside the frame
    cv2.fillConvexPoly(m, np.round(px * 16).astype(np.int32), 1, cv2.LINE_8, 4)
    x0, y0 = max(0, int(lo[0])), max(0, int(lo[1]))
    x1, y1 = min(cols, int(hi[0]) + 1), min(rows, int(hi[1]) + 1)
    mask = m.view(bool)
    if occluded is not None:
        mask[y0:y1, x0:x1] &= ~occluded[y0:y1, x0:x1]
    return (mask, (y0, y1, x0, x1)) if mask[y0:y1, x0:x1].any() else (mask, None)


def clip_near(poly: np.ndarray, near: float = NEAR_M) -> np.ndarray:
    """Sutherland-Hodgman clip of a convex polygon (N, 3) in camera coordinates to Z >= near.

    >>> clip_near(np.array([[0, 0, -1.0], [1, 0, 3.0], [0, 1, 3.0]]), 1.0).round(2).tolist()
    [[0.5, 0.0, 1.0], [1.0, 0.0, 3.0], [0.0, 1.0, 3.0], [0.0, 0.5, 1.0]]
    """
    out = []
    n = len(poly)
    for i in range(n):
        p, q = poly[i], poly[(i + 1) % n]
        pin, qin = p[2] >= near, q[2] >= near
        if pin:
            out.append(p)
        if pin != qin:
            t = (near - p[2]) / (q[2] - p[2])
            out.append(p + t * (q - p))
    return np.array(out) if out else np.empty((0, 3))


def paint(frame: np.ndarray, texture: np.ndarray, h: np.ndarray, mask: np.ndarray, box=None,
          out: np.ndarray | None = None) -> np.ndarray:
    """Draw ``texture`` (rows, cols, 3) [levels; uint8, or floats rounded first] into ``frame`` (H, W, 3)
    uint8 through H (texture -> image) on the pixels of ``mask`` (inside ``box`` = (y0, y1, x0, x1) when
    given): OpenCV's perspective warp, bilinear, edge texels replicated. Returns a new frame, or draws
    into ``out`` (``frame`` itself) and returns it."""
    if box is None:
        if not mask.any():
            return frame
        ys, xs = np.nonzero(mask)
        box = (ys.min(), ys.max() + 1, xs.min(), xs.max() + 1)
    y0, y1, x0, x1 = box
    shift = np.array([[1.0, 0.0, -x0], [0.0, 1.0, -y0], [0.0, 0.0, 1.0]])   # draw only the bounding box
    tex = texture if texture.dtype == np.uint8 else np.clip(np.round(texture), 0, 255).astype(np.uint8)
    warped = cv2.warpPerspective(tex, shift @ h, (int(x1 - x0), int(y1 - y0)), flags=cv2.INTER_LINEAR,
                                 borderMode=cv2.BORDER_REPLICATE)
    out = frame.copy() if out is None else out
    np.copyto(out[y0:y1, x0:x1], warped, where=mask[y0:y1, x0:x1, None])
    return out

"""A ray caster for yards: every pixel's ray comes from the exact fisheye model, so the
images, the boxes and the tags agree with the rig to the pixel.

The world is the ground plane z = 0, yaw-oriented boxes (containers and occluders), a
cylinder of distant buildings and the sky.  Shading: Lambert with a sun and sky light,
corrugation slopes, hard shadows by shadow rays, a specular highlight on painted steel,
sun glare, vignetting, sensor noise.  Textures are mip-mapped; tags are supersampled.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from itertools import combinations

import cv2
import numpy as np

from ..geometry import FisheyeCamera, invert_T, transform_points
from .textures import Backdrop, Texture

FACE_NAMES = ("-x", "+x", "-y", "+y", "-z", "+z")
_PAIRS8 = list(combinations(range(8), 2))


@dataclass
class Tag:
    face: str  # one of FACE_NAMES
    u: float  # centre, face coordinates (m)
    v: float
    size: float  # black square edge (m)
    cells: np.ndarray  # (8, 8) 0/1

    @property
    def plate(self) -> float:
        """Edge of the white plate around the tag: one white cell each side (10 cells)."""
        return self.size * 10.0 / 8.0


@dataclass
class Box:
    """A yaw-oriented box standing at height z0; local frame x along ``size[0]``."""
    center: tuple
    z0: float
    size: tuple  # (L, W, H)
    yaw: float
    textures: dict  # face name -> Texture; missing faces use ``default``
    default: Texture
    owner: int = -1  # container index, or -1 for occluders
    specular: float = 0.0
    tags: list = field(default_factory=list)

    def __post_init__(self):
        L, W, H = self.size
        self.lo = np.array([-L / 2, -W / 2, self.z0])
        self.hi = np.array([L / 2, W / 2, self.z0 + H])
        self.c, self.s = np.cos(self.yaw), np.sin(self.yaw)

    def corners(self) -> np.ndarray:
        xs = np.array([self.lo[0], self.hi[0]])
        ys = np.array([self.lo[1], self.hi[1]])
        zs = np.array([self.lo[2], self.hi[2]])
        g = np.array(np.meshgrid(xs, ys, zs, indexing="ij")).reshape(3, -1).T
        return self.to_world(g)

    def to_local(self, P):
        x, y = P[..., 0] - self.center[0], P[..., 1] - self.center[1]
        return np.stack([self.c * x + self.s * y, -self.s * x + self.c * y, P[..., 2]], axis=-1)

    def to_world(self, Q):
        x, y = Q[..., 0], Q[..., 1]
        return np.stack([self.c * x - self.s * y + self.center[0], self.s * x + self.c * y + self.center[1], Q[..., 2]],
                        axis=-1)

    def dir_to_local(self, D):
        return np.stack([self.c * D[..., 0] + self.s * D[..., 1], -self.s * D[..., 0] + self.c * D[..., 1], D[..., 2]],
                        axis=-1)

    def dir_to_world(self, D):
        return np.stack([self.c * D[..., 0] - self.s * D[..., 1], self.s * D[..., 0] + self.c * D[..., 1], D[..., 2]],
                        axis=-1)

    def intersect(self, o_world, D_world):
        """Entry distance of rays (origin o, unit directions D[..., 3]) into the box; inf on a miss."""
        o = self.to_local(np.asarray(o_world, float)[None])[0]
        dx = (self.c * D_world[..., 0] + self.s * D_world[..., 1]).astype(np.float32)
        dy = (-self.s * D_world[..., 0] + self.c * D_world[..., 1]).astype(np.float32)
        dz = D_world[..., 2]
        tmin = tmax = None
        with np.errstate(divide="ignore", invalid="ignore"):
            for k, d in enumerate((dx, dy, dz)):
                inv = np.float32(1.0) / d
                a = (np.float32(self.lo[k] - o[k])) * inv
                b = (np.float32(self.hi[k] - o[k])) * inv
                lo_k, hi_k = np.fmin(a, b), np.fmax(a, b)
                tmin = lo_k if tmin is None else np.fmax(tmin, lo_k)
                tmax = hi_k if tmax is None else np.fmin(tmax, hi_k)
        hit = (tmax >= tmin) & (tmin > 1e-4)
        return np.where(hit, tmin, np.float32(np.inf))

    def face_uv(self, Q):
        """Face index (into FACE_NAMES) and face coordinates (u, v) in metres for local
        points on the surface; u runs left to right seen from outside, v downwards."""
        L, W, H = self.size
        dist = np.stack([np.abs(Q[:, 0] - self.lo[0]), np.abs(Q[:, 0] - self.hi[0]),
                         np.abs(Q[:, 1] - self.lo[1]), np.abs(Q[:, 1] - self.hi[1]),
                         np.abs(Q[:, 2] - self.lo[2]), np.abs(Q[:, 2] - self.hi[2])], axis=1)
        f = np.argmin(dist, axis=1)
        x, y, z = Q[:, 0], Q[:, 1], Q[:, 2] - self.z0
        u = np.select([f == 0, f == 1, f == 2, f == 3], [W / 2 - y, y + W / 2, x + L / 2, L / 2 - x], x + L / 2)
        v = np.select([f <= 3, f == 4], [H - z, y + W / 2], W / 2 - y)
        return f, u, v


_FACE_NORMALS = np.array([[-1, 0, 0], [1, 0, 0], [0, -1, 0], [0, 1, 0], [0, 0, -1], [0, 0, 1]], float)
# Local direction of increasing u on each face.
_FACE_TANGENTS = np.array([[0, -1, 0], [0, 1, 0], [1, 0, 0], [-1, 0, 0], [1, 0, 0], [1, 0, 0]], float)


@dataclass
class Lighting:
    sun_dir: np.ndarray  # unit vector towards the sun (vision frame)
    sun: np.ndarray  # sun radiance, BGR linear
    ambient: np.ndarray  # sky light, BGR linear
    shadow_strength: float
    specular: float
    shininess: float
    sky_horizon: np.ndarray
    sky_zenith: np.ndarray
    haze: float
    exposure: float
    contrast: float  # < 1 flattens (overcast)
    glare: float
    wet: float = 0.0
    rain: float = 0.0


def lighting_for(weather: str, sun_azimuth: float, sun_elevation: float) -> Lighting:
    def d(az, el):
        return np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    if weather == "sunny":
        return Lighting(d(sun_azimuth, sun_elevation), np.array([0.88, 0.97, 1.05]) * 2.6,
                        np.array([1.0, 0.9, 0.8]) * 0.55, 1.0, 0.55, 40.0,
                        np.array([0.95, 0.8, 0.62]), np.array([0.75, 0.42, 0.18]), 0.18, 0.95, 1.0, 1.0)
    # Overcast and rain: light from a bright sky, weak and nearly overhead.
    el = np.radians(72.0)
    base = Lighting(d(sun_azimuth, el), np.array([1.0, 1.0, 1.0]) * 0.55, np.array([1.0, 1.0, 0.98]) * 1.35, 0.55,
                    0.08, 10.0, np.array([0.86, 0.86, 0.85]), np.array([0.78, 0.77, 0.76]), 0.38, 1.0, 0.72, 0.0)
    if weather == "rain":
        base.ambient = base.ambient * 0.72
        base.sun = base.sun * 0.7
        base.haze = 0.55
        base.wet = 0.35
        base.rain = 1.0
    return base


@dataclass
class World:
    boxes: list
    ground: tuple  # (fine Texture, coarse Texture)
    backdrop: Backdrop
    light: Lighting
    n_owners: int


def _srgb_to_lin(x):
    return np.power(x, 2.2, dtype=np.float32)


def sample(tex: Texture, u, v, footprint_m) -> np.ndarray:
    """Bilinear lookup (N, 4) float32 0..255 at face coordinates (metres), from the mip
    level that matches each pixel's footprint on the surface."""
    n = len(u)
    out = np.empty((n, 4), np.float32)
    if n == 0:
        return out
    lvl = np.clip(np.floor(np.log2(np.maximum(footprint_m * tex.ppm, 1e-6)) + 0.5), 0, len(tex.levels) - 1).astype(int)
    border = cv2.BORDER_WRAP if tex.wrap else cv2.BORDER_REPLICATE
    for L in np.unique(lvl):
        sel = np.nonzero(lvl == L)[0]
        f = tex.ppm / (2 ** L)
        mx = (u[sel] * f - 0.5).astype(np.float32)
        my = (v[sel] * f - 0.5).astype(np.float32)
        if tex.wrap:
            img = tex.levels[L]
            mx = np.mod(mx, img.shape[1]).astype(np.float32)
            my = np.mod(my, img.shape[0]).astype(np.float32)
        m = len(sel)
        cols = 1024
        rows = (m + cols - 1) // cols
        pad = rows * cols - m
        mx2 = np.pad(mx, (0, pad)).reshape(rows, cols)
        my2 = np.pad(my, (0, pad)).reshape(rows, cols)
        r = cv2.remap(tex.levels[L], mx2, my2, cv2.INTER_LINEAR, borderMode=border)
        out[sel] = r.reshape(-1, 4)[:m]
    return out


_FOV_CACHE: dict = {}


def camera_fov_theta(camera: FisheyeCamera) -> float:
    """Largest incidence angle (radians) that reaches the image: at its farthest corner."""
    key = tuple(camera.params) + (camera.width, camera.height)
    if key not in _FOV_CACHE:
        w, h = camera.width, camera.height
        border = np.array([[0, 0], [w, 0], [0, h], [w, h], [w / 2, 0], [w / 2, h], [0, h / 2], [w, h / 2]], float) - 0.5
        r = camera.unproject(border)
        _FOV_CACHE[key] = float(np.nanmax(np.arccos(np.clip(r[:, 2], -1, 1))))
    return _FOV_CACHE[key]


def _region(camera: FisheyeCamera, cam_from_world, points_world, margin=3):
    """Pixel rectangle (r0, r1, c0, c1) covering the image of the convex hull of points;
    the whole image when part of it is behind the camera."""
    P = np.asarray(points_world)
    k = len(P)
    pairs = _PAIRS8 if k == 8 else list(combinations(range(k), 2))
    a = np.array([P[i] for i, _ in pairs])
    b = np.array([P[j] for _, j in pairs])
    s = np.linspace(0, 1, 9)[None, :, None]
    S = (a[:, None] * (1 - s) + b[:, None] * s).reshape(-1, 3)
    Pc = transform_points(cam_from_world, S)
    theta = np.arctan2(np.hypot(Pc[:, 0], Pc[:, 1]), Pc[:, 2])
    if np.all(theta > camera_fov_theta(camera) + 0.05):
        return None  # entirely outside the lens' field of view
    if np.any(theta > 0.85 * np.pi):
        return 0, camera.height, 0, camera.width  # wraps around behind the lens: be safe
    # The fisheye projection is continuous up to theta = pi, so the samples' images bound
    # the hull's image even for points behind the principal plane.
    uv, valid = camera.project(Pc)
    if not np.all(valid):
        return 0, camera.height, 0, camera.width
    c0, r0 = np.floor(uv.min(axis=0)).astype(int) - margin
    c1, r1 = np.ceil(uv.max(axis=0)).astype(int) + margin
    r0, r1 = max(r0, 0), min(r1, camera.height)
    c0, c1 = max(c0, 0), min(c1, camera.width)
    if r0 >= r1 or c0 >= c1:
        return None
    return r0, r1, c0, c1


def _sky(world: World, D):
    """Sky radiance (N, 3) BGR linear for unit directions D."""
    L = world.light
    el = np.arcsin(np.clip(D[:, 2], -1, 1))
    az = np.arctan2(D[:, 1], D[:, 0])
    t = np.clip(el / (np.pi / 2), 0, 1)[:, None] ** 0.6
    col = L.sky_horizon * (1 - t) + L.sky_zenith * t
    cl = world.backdrop.clouds
    ci = np.clip((el / (np.pi / 2) * (cl.shape[0] - 1)).astype(int), 0, cl.shape[0] - 1)
    cj = (((az + np.pi) / (2 * np.pi)) * (cl.shape[1] - 1)).astype(int)
    cloud = cl[ci, cj][:, None]
    white = np.array([0.95, 0.95, 0.95]) if L.glare > 0 else np.array([0.92, 0.92, 0.91])
    col = col * (1 - 0.6 * cloud) + white * 0.6 * cloud
    if L.glare > 0:
        cosang = D @ L.sun_dir
        col = col + (np.exp((cosang - 1) / 0.0008) * 40 + np.exp((cosang - 1) / 0.02) * 0.6)[:, None]
    return (col * 1.1).astype(np.float32)


def render(world: World, camera: FisheyeCamera, rays_cam: np.ndarray, T_vision_camera: np.ndarray,
           rng: np.random.Generator, cam_rays_coarse=None):
    """Render one image.

    ``rays_cam``: (H, W, 3) unit rays of the camera (``camera.pixel_rays()``).
    Returns ``(image_bgr_uint8, owner (H, W) int16, stats)``; ``owner`` holds the container
    index seen at each pixel (-1 elsewhere); ``stats[i]`` has, per container, visible and
    unoccluded pixel counts, the visible box and the full (unoccluded) box."""
    H, W = camera.height, camera.width
    cam_from_world = invert_T(T_vision_camera)
    R = T_vision_camera[:3, :3].astype(np.float32)
    o = T_vision_camera[:3, 3]
    D = (rays_cam.reshape(-1, 3) @ R.T).reshape(H, W, 3)
    valid = np.isfinite(D[..., 0])
    D = np.where(valid[..., None], D, np.float32(0.0))
    D[~valid, 2] = 1.0  # invalid rays look up into the sky and are painted black later

    depth = np.full((H, W), np.inf, np.float32)
    hit = np.full((H, W), -1, np.int16)  # box index; -2 ground
    with np.errstate(divide="ignore"):
        tg = np.where(D[..., 2] < -1e-6, -o[2] / D[..., 2], np.inf).astype(np.float32)
    ground = np.isfinite(tg)
    depth[ground] = tg[ground]
    hit[ground] = -2

    stats = [dict(unoccluded=0, visible=0, full_box=None, visible_box=None) for _ in range(world.n_owners)]
    for bi, box in enumerate(world.boxes):
        reg = _region(camera, cam_from_world, box.corners())
        if reg is None:
            continue
        r0, r1, c0, c1 = reg
        t = box.intersect(o, D[r0:r1, c0:c1]).astype(np.float32)
        t[~valid[r0:r1, c0:c1]] = np.inf
        got = np.isfinite(t)
        if not got.any():
            continue
        if box.owner >= 0:
            st = stats[box.owner]
            st["unoccluded"] += int(got.sum())
            rr, cc = np.nonzero(got)
            b = [c0 + cc.min(), r0 + rr.min(), c0 + cc.max() + 1, r0 + rr.max() + 1]
            st["full_box"] = b if st["full_box"] is None else [min(st["full_box"][0], b[0]), min(st["full_box"][1], b[1]),
                                                              max(st["full_box"][2], b[2]), max(st["full_box"][3], b[3])]
        sub_d = depth[r0:r1, c0:c1]
        closer = t < sub_d
        sub_d[closer] = t[closer]
        hit[r0:r1, c0:c1][closer] = bi

    # Distant buildings: a vertical cylinder around the yard; only rays that reach past the
    # near yard can meet it.
    bd = world.backdrop
    L = world.light
    Df = D.reshape(-1, 3)
    depth_f = depth.ravel()
    flat_hit = hit.ravel()
    far = np.nonzero((depth_f > 0.5 * bd.radius) & valid.ravel())[0]
    Dfar = Df[far]
    oc = (o[:2] - bd.center).astype(np.float32)
    a = np.sum(Dfar[:, :2] ** 2, axis=1)
    bq = 2 * (Dfar[:, 0] * oc[0] + Dfar[:, 1] * oc[1])
    cq = np.float32(oc @ oc - bd.radius ** 2)
    with np.errstate(invalid="ignore", divide="ignore"):
        tc = (-bq + np.sqrt(np.maximum(bq * bq - 4 * a * cq, 0))) / (2 * a)
    zc = o[2] + tc * Dfar[:, 2]
    px = o[0] + tc * Dfar[:, 0] - bd.center[0]
    py = o[1] + tc * Dfar[:, 1] - bd.center[1]
    arc = (np.arctan2(py, px) % (2 * np.pi)) * bd.radius
    col_i = np.clip((arc * bd.facade.ppm).astype(int), 0, len(bd.skyline) - 1)
    building = (tc < depth_f[far]) & (zc < bd.skyline[col_i]) & (a > 1e-9)
    bi_ = far[building]
    flat_hit[bi_] = -3
    depth_f[bi_] = tc[building]

    img = np.zeros((H, W, 3), np.float32)
    pix_ang = 1.0 / camera.fx
    normals = np.zeros((H * W, 3), np.float32)
    albedo = np.zeros((H * W, 3), np.float32)
    spec_k = np.zeros(H * W, np.float32)
    surface = flat_hit != -1
    P = np.where(surface[:, None], o.astype(np.float32) + np.where(surface, depth_f, 0)[:, None] * Df, 0).astype(
        np.float32)

    # Ground.
    gi = np.nonzero(flat_hit == -2)[0]
    if len(gi):
        cosi = np.abs(Df[gi, 2])
        fp = depth_f[gi] * pix_ang / np.maximum(cosi, 0.08) ** 0.7
        fine, coarse = world.ground
        a1 = sample(fine, P[gi, 0], P[gi, 1], fp)[:, :3]
        a2 = sample(coarse, P[gi, 0], P[gi, 1], fp)[:, :1] / 128.0
        albedo[gi] = _srgb_to_lin(np.clip(a1 * a2 / 255.0, 0, 1))
        normals[gi] = (0, 0, 1)
        spec_k[gi] = L.wet

    # Boxes.
    for bi, box in enumerate(world.boxes):
        ii = np.nonzero(flat_hit == bi)[0]
        if not len(ii):
            continue
        Q = box.to_local(P[ii].astype(float))
        f, u, v = box.face_uv(Q)
        n_loc = _FACE_NORMALS[f]
        cosi = np.abs(np.sum(box.dir_to_local(Df[ii]) * n_loc, axis=1))
        fp = depth_f[ii] * pix_ang / np.maximum(cosi, 0.08) ** 0.7
        tex_vals = np.empty((len(ii), 4), np.float32)
        for fi in np.unique(f):
            sel = f == fi
            tex = box.textures.get(FACE_NAMES[fi], box.default)
            tex_vals[sel] = sample(tex, u[sel], v[sel], fp[sel])
        alb = tex_vals[:, :3] / 255.0
        slope = (tex_vals[:, 3] - 128.0) / 127.0
        for tag in box.tags:
            fi = FACE_NAMES.index(tag.face)
            on = (f == fi) & (np.abs(u - tag.u) < tag.plate / 2 + 0.02) & (np.abs(v - tag.v) < tag.plate / 2 + 0.02)
            if on.any():
                alb[on] = _supersample_tag(box, tag, fi, camera, T_vision_camera, ii[on], W)
                slope[on] = 0.0
        albedo[ii] = _srgb_to_lin(np.clip(alb, 0, 1))
        n = n_loc + 0.35 * slope[:, None] * _FACE_TANGENTS[f]
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        normals[ii] = box.dir_to_world(n)
        spec_k[ii] = box.specular

    # Buildings.
    if len(bi_):
        fp = depth_f[bi_] * pix_ang
        albedo[bi_] = _srgb_to_lin(np.clip(sample(bd.facade, arc[building], bd.height_m - zc[building], fp)[:, :3]
                                           / 255.0, 0, 1))
        nb = -np.stack([px[building], py[building], np.zeros(len(bi_), np.float32)], axis=1)
        normals[bi_] = nb / np.linalg.norm(nb, axis=1, keepdims=True)

    sun_vis = np.ones(H * W, np.float32)
    if L.shadow_strength > 0:
        sun_vis = _shadows(world, camera, cam_from_world, P, normals, flat_hit, H, W)
    sun_dir = L.sun_dir.astype(np.float32)
    nd = np.clip(normals @ sun_dir, 0, None)
    # Sky light: more from above, and more from the sun's side of the sky, so corrugation
    # still shows on walls in shade.
    s_h = np.array([L.sun_dir[0], L.sun_dir[1], 0.0], np.float32) / max(np.hypot(L.sun_dir[0], L.sun_dir[1]), 1e-6)
    sky_w = ((0.55 + 0.45 * normals[:, 2]) * (0.8 + 0.2 * (normals @ s_h)))[:, None]
    shade = L.ambient.astype(np.float32) * sky_w + \
        L.sun.astype(np.float32) * (nd * (1 - L.shadow_strength * (1 - sun_vis)))[:, None]
    rad = albedo * shade
    # Specular highlight (painted steel; wet asphalt in rain): Blinn-Phong.
    spec_on = np.nonzero(spec_k > 0)[0]
    if len(spec_on):
        hv = sun_dir[None] - Df[spec_on]
        hv /= np.linalg.norm(hv, axis=1, keepdims=True)
        sp = np.clip(np.sum(normals[spec_on] * hv, axis=1), 0, 1) ** L.shininess
        rad[spec_on] += (spec_k[spec_on] * L.specular * sp * sun_vis[spec_on])[:, None] * L.sun.astype(np.float32)
    # Aerial haze towards the horizon colour.
    hz = (1 - np.exp(np.where(surface, depth_f, 0) * np.float32(-L.haze * 10 / 400.0)))[:, None]
    rad = rad * (1 - hz) + (L.sky_horizon * 1.1).astype(np.float32) * hz
    flat_img = img.reshape(-1, 3)
    flat_img[:] = rad
    sky_i = np.nonzero(~surface)[0]
    flat_img[sky_i] = _sky(world, Df[sky_i])

    img = _camera_effects(img, camera, rays_cam, L, cam_from_world, valid, rng)

    owner = np.full((H, W), -1, np.int16)
    for bi, box in enumerate(world.boxes):
        if box.owner >= 0:
            owner[hit == bi] = box.owner
    for k, st in enumerate(stats):
        if st["unoccluded"] == 0:
            continue
        rr, cc = np.nonzero(owner == k)
        st["visible"] = int(len(rr))
        if len(rr):
            st["visible_box"] = [int(cc.min()), int(rr.min()), int(cc.max()) + 1, int(rr.max()) + 1]
        st["full_box"] = [int(x) for x in st["full_box"]]
    return img, owner, stats


def _supersample_tag(box: Box, tag: Tag, fi: int, camera: FisheyeCamera, T_vision_camera, flat_idx, W, n=4):
    """Albedo (M, 3) of pixels on a tag plate, averaged over n x n subpixel rays that are
    intersected exactly with the face plane (tags need clean edges to be detected)."""
    rows, cols = np.divmod(flat_idx, W)
    offs = (np.arange(n) + 0.5) / n - 0.5
    ou, ov = np.meshgrid(offs, offs)
    uv = np.stack([(cols[:, None] + ou.ravel()[None]).ravel(), (rows[:, None] + ov.ravel()[None]).ravel()], axis=1)
    rays = camera.unproject(uv)
    Dw = rays @ T_vision_camera[:3, :3].T
    o = T_vision_camera[:3, 3]
    ol = box.to_local(o[None].astype(float))[0]
    dl = box.dir_to_local(Dw)
    nrm = _FACE_NORMALS[fi]
    axis = int(np.argmax(np.abs(nrm)))
    plane = box.hi[axis] if nrm[axis] > 0 else box.lo[axis]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (plane - ol[axis]) / dl[:, axis]
    Q = ol + t[:, None] * dl
    Q[:, axis] = plane
    _, u, v = box.face_uv(Q)
    # Outside the plate: the wall texture at full resolution.
    wall = sample(box.textures.get(FACE_NAMES[fi], box.default), u, v, np.zeros(len(u)))[:, :3] / 255.0
    du, dv = u - tag.u, v - tag.v
    cell = tag.size / 8.0
    in_plate = (np.abs(du) < tag.plate / 2) & (np.abs(dv) < tag.plate / 2)
    in_tag = (np.abs(du) < tag.size / 2) & (np.abs(dv) < tag.size / 2)
    ci = np.clip(((dv + tag.size / 2) / cell).astype(int), 0, 7)
    cj = np.clip(((du + tag.size / 2) / cell).astype(int), 0, 7)
    val = np.where(in_tag, tag.cells[ci, cj], 1.0)
    paper = np.where(val > 0.5, 0.86, 0.05)[:, None].astype(np.float32)
    res = np.where(in_plate[:, None], paper, wall)
    res[~np.isfinite(t)] = wall[~np.isfinite(t)]
    return res.reshape(-1, n * n, 3).mean(axis=1)


def _shadows(world: World, camera, cam_from_world, P, normals, flat_hit, H, W) -> np.ndarray:
    """1 where the sun is visible from the surface point, 0 in shadow."""
    S = world.light.sun_dir
    vis = np.ones(H * W, np.float32)
    surf = (flat_hit != -1) & (flat_hit != -3)
    for bi, box in enumerate(world.boxes):
        C = box.corners()
        proj = C - S[None] * (C[:, 2:3] / S[2])
        vol = np.concatenate([C, proj])
        reg = _region(camera, cam_from_world, vol)
        if reg is None:
            continue
        r0, r1, c0, c1 = reg
        lo, hi = vol.min(axis=0), vol.max(axis=0)
        P2 = P.reshape(H, W, 3)[r0:r1, c0:c1]
        h2 = flat_hit.reshape(H, W)[r0:r1, c0:c1]
        cand = surf.reshape(H, W)[r0:r1, c0:c1] & (h2 != bi) & (P2[..., 2] < hi[2]) & \
            (P2[..., 0] >= lo[0]) & (P2[..., 0] <= hi[0]) & (P2[..., 1] >= lo[1]) & (P2[..., 1] <= hi[1])
        rr, cc = np.nonzero(cand)
        idx = (rr + r0) * W + (cc + c0)
        if not len(idx):
            continue
        origin = P[idx] + 0.01 * normals[idx]
        Ql = box.to_local(origin.astype(float))
        dl = box.dir_to_local(S[None])[0]
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / dl
            t1 = (box.lo - Ql) * inv
            t2 = (box.hi - Ql) * inv
        tmin = np.nanmax(np.minimum(t1, t2), axis=1)
        tmax = np.nanmin(np.maximum(t1, t2), axis=1)
        blocked = (tmax >= np.maximum(tmin, 0)) & (tmax > 0)
        vis[idx[blocked]] = 0.0
    return vis


def _camera_effects(img, camera: FisheyeCamera, rays_cam, L: Lighting, cam_from_world, valid, rng):
    """Exposure, glare, vignetting, lens softness, noise, tone curve -> uint8 BGR."""
    H, W = img.shape[:2]
    cos_t = np.clip(rays_cam[..., 2], 0, 1)
    img *= (0.7 + 0.3 * cos_t ** 2)[..., None]  # vignetting of a fisheye lens
    if L.glare > 0:
        s_cam = cam_from_world[:3, :3] @ L.sun_dir
        ang = np.arccos(np.clip(np.nan_to_num(rays_cam.reshape(-1, 3)) @ s_cam, -1, 1)).reshape(H, W)
        # Veiling glare around the sun and a faint haze over the whole frame when it is near.
        img += (L.glare * (0.9 * np.exp(-ang / 0.12) + 0.12 * np.exp(-ang / 0.6)))[..., None].astype(np.float32)
    if L.rain > 0:
        streaks = np.zeros((H, W), np.float32)
        for _ in range(int(H * W / 2500)):
            x, y = rng.uniform(0, W), rng.uniform(0, H)
            ln = rng.uniform(8, 30) * H / 1080
            cv2.line(streaks, (int(x), int(y)), (int(x + 0.15 * ln), int(y + ln)), 1.0, 1, cv2.LINE_AA)
        img = img * 0.97 + (streaks * 0.12)[..., None]
    img *= L.exposure
    img = img / (1.0 + 0.35 * img)  # soft shoulder instead of hard clipping in the highlights
    img = np.power(np.clip(img, 0, None) / (1.0 / 1.35), 1 / 2.2)
    img = 0.5 + (img - 0.5) * L.contrast
    img = cv2.GaussianBlur(img, (0, 0), 0.55 * max(W / 1920, 0.35))
    out = img * 255.0
    out += 1.6 * rng.standard_normal(out.shape[:2], dtype=np.float32)[..., None] + \
        rng.standard_normal(out.shape, dtype=np.float32) * np.sqrt(np.clip(out, 0, 255) / 64.0)
    out[~valid] = 0
    return np.clip(out, 0, 255).astype(np.uint8)

"""Per-pixel rendering of the tissue surface and the instrument, for one camera.

Geometry is solved on a grid of nodes every 4th pixel (the "geometry grid") and upsampled exactly
(bilinear) to full resolution;
only the texture lookup and the final compositing run per pixel.  The surface is smooth, so the
upsampled texture coordinates and depth differ from a per-pixel solution by far less than a pixel.

Shading: a point light at the endoscope tip (shared by both cameras), inverse-square fall-off,
Lambertian diffuse plus a Blinn-Phong specular lobe (wet tissue, metal), so highlights move with
the view and differ slightly between the left and right images, as in a real endoscope.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional, Sequence

import cv2
import numpy as np

from .camera import CameraPose, StereoRig
from .surface import GridFrame, HX, HY, H, WX, WY
from .texture import TextureFrame

NOMINAL_DISTANCE_MM = 80.0  # at this light distance a surface facing the light has diffuse gain 1
NEAREST_LIGHT_MM = 45.0
NEWTON_ITERATIONS = 3  # converged to the grid interpolation's resolution (~0.01 mm) by then
MULT_ONE = 4096.0  # fixed-point 1.0 of the shading multiplier
BUMP_MM = 0.6  # cell of the micro-relief (mm on the tissue)
BUMP_SLOPE = 0.06  # its RMS slope


@dataclass(frozen=True)
class Cylinder:
    """A finite cylinder from ``a`` to ``b`` (world mm) of ``radius`` with a metal material."""

    a: np.ndarray
    b: np.ndarray
    radius: float
    albedo: Sequence[float]  # BGR
    specular: float
    shininess: float


@dataclass
class ViewBuffers:
    """What one camera sees, on the geometry grid (gh, gw) and at full resolution."""

    image: np.ndarray  # (H, W, 3) uint8 BGR
    depth: np.ndarray  # (H, W) float32 mm along the optical axis (tissue or instrument)
    uv: np.ndarray  # (gh, gw, 2) float32 rest coordinates (mm) of the tissue seen at each node
    tissue_depth: np.ndarray  # (gh, gw) float32 mm
    instrument: np.ndarray  # (gh, gw) bool: instrument in front of the tissue
    smoke: np.ndarray  # (gh, gw) float32 smoke opacity


@dataclass
class Effects:
    """Image-formation effects of one frame."""

    exposure: float = 1.0
    smoke_density: float = 0.0
    smoke_time_s: float = 0.0
    blur_px: Sequence[float] = (0.0, 0.0)  # image motion during the exposure
    noise_sigma: float = 0.0  # grey levels
    noise_offset: Sequence[int] = (0, 0)


class Renderer:
    """Renders views of one scene: its rig, texture and surface grid placement are fixed.

    Geometry nodes are every ``STEP`` pixels, at x = STEP*(i - 1) + (STEP - 1)/2 (one node beyond
    each image border), so that ``cv2.resize`` by STEP followed by a crop is exact bilinear
    interpolation of the nodes at every pixel.
    """

    STEP = 4

    def __init__(self, rig: StereoRig, texture: np.ndarray, tex_frame: TextureFrame,
                 grid_frame: GridFrame, seed: int):
        step = self.STEP
        if rig.width % step or rig.height % step:
            raise ValueError(f"image width and height must be multiples of {step}")
        self.rig = rig
        self.texture = texture
        self.tex_frame = tex_frame
        self.grid_frame = grid_frame
        self.node0 = -step + (step - 1) / 2.0  # pixel coordinate of node 0 (both axes)
        gw, gh = rig.width // step + 2, rig.height // step + 2
        gx, gy = np.meshgrid(self.node0 + step * np.arange(gw, dtype=np.float32),
                             self.node0 + step * np.arange(gh, dtype=np.float32))
        # Ray directions in the camera frame, scaled so that the ray parameter is the depth Z.
        self.rays_cam = np.stack([(gx - rig.cx) / rig.focal_px, (gy - rig.cy) / rig.focal_px,
                                  np.ones_like(gx)], -1).astype(np.float32)
        self.ray_x = np.ascontiguousarray(self.rays_cam[..., 0])
        self.ray_y = np.ascontiguousarray(self.rays_cam[..., 1])
        rng = np.random.default_rng([seed, 5150])
        small = rng.random((40, 40), dtype=np.float32)
        smoke = cv2.resize(np.tile(small, (2, 2)), (1024, 1024), interpolation=cv2.INTER_LINEAR)
        smoke = cv2.GaussianBlur(smoke, (0, 0), 12.0)  # the crop below keeps away from the borders
        self.smoke_noise = np.ascontiguousarray(smoke[256:768, 256:768])
        self.noise_bank = rng.standard_normal((rig.height + 64, rig.width + 64, 3),
                                              dtype=np.float32)
        self._noise_cache = {}
        # Micro-relief of wet tissue, fixed to the material: it breaks the specular highlight into
        # glints and makes it slide over the texture as the view changes.
        bw, bh = int(tex_frame.width * tex_frame.texel_mm / BUMP_MM), int(tex_frame.height * tex_frame.texel_mm / BUMP_MM)
        coarse = rng.standard_normal((bh // 3 + 2, bw // 3 + 2, 2)).astype(np.float32)
        self.bump = cv2.resize(coarse, (bw + 6, bh + 6), interpolation=cv2.INTER_CUBIC)[:bh, :bw].copy()

    def node_index(self, px: np.ndarray) -> np.ndarray:
        """Full-resolution pixel coordinates (..., 2) -> fractional node indices (..., 2)."""
        return (np.asarray(px, float) - self.node0) / self.STEP

    def sample_nodes(self, node_image: np.ndarray, px: np.ndarray) -> np.ndarray:
        """Bilinear sample of a node image at full-resolution pixels (N, 2), as the upsampling does."""
        g = self.node_index(px)
        gh, gw = node_image.shape[:2]
        x0 = np.clip(np.floor(g[:, 0]).astype(int), 0, gw - 2)
        y0 = np.clip(np.floor(g[:, 1]).astype(int), 0, gh - 2)
        fx, fy = g[:, 0] - x0, g[:, 1] - y0
        if node_image.ndim == 3:
            fx, fy = fx[:, None], fy[:, None]
        return ((1 - fx) * (1 - fy) * node_image[y0, x0] + fx * (1 - fy) * node_image[y0, x0 + 1]
                + (1 - fx) * fy * node_image[y0 + 1, x0] + fx * fy * node_image[y0 + 1, x0 + 1])

    def upsample(self, node_image: np.ndarray) -> np.ndarray:
        """Node image -> full resolution (exact bilinear interpolation of the nodes)."""
        step, rig = self.STEP, self.rig
        gh, gw = node_image.shape[:2]
        big = cv2.resize(node_image, (gw * step, gh * step), interpolation=cv2.INTER_LINEAR)
        # A strided view: OpenCV takes it as it is (row step), so the crop costs no copy.
        return big[step:step + rig.height, step:step + rig.width]

    # -- geometry -------------------------------------------------------------------------------
    def intersect_surface(self, grid: np.ndarray, pose: CameraPose, hgrid: Optional[np.ndarray] = None):
        """Depth s (gh, gw), world points and world ray directions (each a list of three (gh, gw)
        planes x, y, z), and surface samples (gh, gw, 5) of each node's ray.

        Newton's method on g(s) = C_z + s d_z - H(C_xy + s d_xy), from the plane at mean height;
        d is scaled so that s is the depth along the optical axis.
        """
        g = self.grid_frame
        if hgrid is None:  # the height channels alone, contiguous: 40 % less to interpolate
            hgrid = np.ascontiguousarray(grid[..., :3])
        R = pose.R.astype(np.float32)
        d = [R[k, 0] * self.ray_x + R[k, 1] * self.ray_y + R[k, 2] for k in range(3)]
        dx, dy, dz = d
        C = pose.C.astype(np.float32)
        mean_h = float(hgrid[::8, ::8, 0].mean())
        s = (mean_h - C[2]) / dz
        inv = np.float32(1.0 / g.step_mm)
        mx0, my0 = (C[0] - g.x0) * inv, (C[1] - g.y0) * inv
        dxs, dys = dx * inv, dy * inv
        for _ in range(NEWTON_ITERATIONS):
            sample = cv2.remap(hgrid, mx0 + s * dxs, my0 + s * dys, cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_REPLICATE)
            residual = C[2] + s * dz - sample[..., H]
            slope = dz - sample[..., HX] * dx - sample[..., HY] * dy
            s = s - residual / slope
        sample = cv2.remap(grid, mx0 + s * dxs, my0 + s * dys, cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_REPLICATE)
        points = [C[k] + s * d[k] for k in range(3)]
        return s.astype(np.float32), points, sample, d

    @staticmethod
    def intersect_cylinder(origin: np.ndarray, d: np.ndarray, cyl: Cylinder, px_per_mm_at_1mm: float):
        """Rays origin + s d (d: (N, 3)) against ``cyl``: indices of the rays that touch it, and
        their soft coverage, depth and unit normals.

        Coverage ramps from 0 to 1 over one node across the silhouette (anti-aliasing); where the
        ray misses, depth and normal are those of its closest approach to the axis.
        """
        axis = cyl.b - cyl.a
        length = float(np.linalg.norm(axis))
        axis = (axis / length).astype(np.float32)
        m = (origin - cyl.a).astype(np.float32)
        m_ax = float(m @ axis)
        m_perp = m - m_ax * axis
        mm = float(m_perp @ m_perp)
        d_ax = d @ axis
        half_b = d @ m_perp  # = d_perp . m_perp, as m_perp is orthogonal to the axis
        qa = np.einsum("ij,ij->i", d, d) - d_ax * d_ax
        closest_s = -half_b / qa
        dist2 = np.maximum(mm - half_b * half_b / qa, 0.0)
        # Only rays passing within half a node of the surface can have any coverage.
        reach = cyl.radius + 0.5 * np.maximum(closest_s, 1.0) / px_per_mm_at_1mm
        idx = np.flatnonzero((dist2 < reach * reach) & (closest_s > 1.0))
        d, d_ax, half_b, qa = d[idx], d_ax[idx], half_b[idx], qa[idx]
        disc = half_b * half_b - qa * (mm - cyl.radius ** 2)
        hit = disc > 0
        s = np.where(hit, (-half_b - np.sqrt(np.where(hit, disc, 0.0))) / qa, closest_s[idx])
        t = m_ax + s * d_ax
        dist = np.sqrt(dist2[idx])
        nodes_per_mm = px_per_mm_at_1mm / np.maximum(s, 1.0)
        coverage = np.clip(0.5 + (cyl.radius - dist) * nodes_per_mm, 0.0, 1.0)
        # The flat ends fade over one node too (the axial distance is foreshortened, but it is
        # only anti-aliasing).
        coverage *= np.clip(0.5 + np.minimum(t, length - t) * nodes_per_mm, 0.0, 1.0)
        coverage *= s > 1.0
        radial = m + s[:, None] * d - t[:, None] * axis
        normal = radial / np.maximum(np.linalg.norm(radial, axis=1, keepdims=True), 1e-6)
        return idx, coverage.astype(np.float32), s.astype(np.float32), normal

    def instrument_layer(self, pose: CameraPose, d: np.ndarray, cylinders: List[Cylinder],
                         light: np.ndarray, exposure: float):
        """Coverage (gh, gw), depth (gh, gw) (inf = none) and shaded colour (gh, gw, 3)."""
        gh, gw = d[0].shape
        cover = np.zeros((gh, gw), np.float32)
        depth = np.full((gh, gw), np.inf, np.float32)
        colour = np.zeros((gh, gw, 3), np.float32)
        px_scale = self.rig.focal_px / self.STEP  # nodes per mm at 1 mm depth
        for cyl in cylinders:
            box = self._node_box(pose, cyl)
            if box is None:
                continue
            j0, j1, i0, i1 = box
            rays = np.stack([plane[j0:j1, i0:i1].ravel() for plane in d], -1)
            near, c, s, n = self.intersect_cylinder(pose.C, rays, cyl, px_scale)
            sub_d = depth[j0:j1, i0:i1].reshape(-1)
            sub_c = cover[j0:j1, i0:i1].reshape(-1)
            keep = np.flatnonzero((c > 0) & ((s < sub_d[near]) | (sub_c[near] < c)))
            if keep.size == 0:
                continue
            idx, c, s, n = near[keep], c[keep], s[keep], n[keep]
            p = pose.C + s[:, None] * rays[idx]
            shade = _shade(p, n, pose.C, light, np.asarray(cyl.albedo, np.float32),
                           cyl.specular, cyl.shininess, ambient=0.12)
            front = s <= sub_d[idx]
            sub_c[idx] = np.maximum(c, sub_c[idx])
            sub_d[idx] = np.minimum(s, sub_d[idx])
            sub_col = colour[j0:j1, i0:i1].reshape(-1, 3)
            sub_col[idx[front]] = shade[front] * exposure
            cover[j0:j1, i0:i1] = sub_c.reshape(j1 - j0, i1 - i0)
            depth[j0:j1, i0:i1] = sub_d.reshape(j1 - j0, i1 - i0)
            colour[j0:j1, i0:i1] = sub_col.reshape(j1 - j0, i1 - i0, 3)
        return cover, depth, colour

    def _node_box(self, pose: CameraPose, cyl: Cylinder):
        """Node rows/cols that may see the cylinder, or None."""
        ts = np.linspace(0.0, 1.0, 48)[:, None]
        pts = cyl.a + ts * (cyl.b - cyl.a)
        pc = pose.to_camera(pts)
        front = pc[:, 2] > 2.0
        if not front.any():
            return None
        pc = pc[front]
        rig = self.rig
        u = rig.focal_px * pc[:, 0] / pc[:, 2] + rig.cx
        v = rig.focal_px * pc[:, 1] / pc[:, 2] + rig.cy
        r = rig.focal_px * cyl.radius / pc[:, 2] + 3 * self.STEP
        if not front.all():  # the cylinder reaches behind the camera: its image is unbounded
            r = r + rig.width
        gh, gw = self.rays_cam.shape[:2]
        (i0, j0), (i1, j1) = self.node_index([np.min(u - r), np.min(v - r)]), \
            self.node_index([np.max(u + r), np.max(v + r)])
        i0, i1 = max(0, int(i0)), min(gw, int(i1) + 2)
        j0, j1 = max(0, int(j0)), min(gh, int(j1) + 2)
        if i0 >= i1 or j0 >= j1:
            return None
        return j0, j1, i0, i1

    # -- one view -------------------------------------------------------------------------------
    def render(self, grid: np.ndarray, pose: CameraPose, light: np.ndarray,
               cylinders: List[Cylinder], effects: Effects, want_depth: bool = True,
               texture: Optional[np.ndarray] = None, hgrid: Optional[np.ndarray] = None) -> ViewBuffers:
        """Render one camera's image (and depth) of the surface ``grid`` and the instrument."""
        tex = self.texture if texture is None else texture
        s, points, sample, d = self.intersect_surface(grid, pose, hgrid)
        # Texture coordinates of the tissue seen at each node.
        u = points[0] - sample[..., WX]
        v = points[1] - sample[..., WY]
        tf = self.tex_frame
        # Tissue shading, with the micro-relief perturbing the normals.
        bump = cv2.remap(self.bump, (u - tf.u0) / BUMP_MM, (v - tf.v0) / BUMP_MM, cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REFLECT_101)
        nx = BUMP_SLOPE * bump[..., 0] - sample[..., HX]
        ny = BUMP_SLOPE * bump[..., 1] - sample[..., HY]
        inv_n = 1.0 / np.sqrt(nx * nx + ny * ny + 1.0)
        normal = [nx * inv_n, ny * inv_n, inv_n]
        diffuse, spec = _light_terms(points, normal, pose.C, light, shininess=128)
        exposure = effects.exposure
        mult = np.repeat((exposure * (0.08 + 1.05 * diffuse))[..., None], 3, axis=-1)
        add = np.repeat((exposure * 255.0 * (0.5 * spec))[..., None], 3, axis=-1)
        # Instrument in front of the tissue.
        cover, inst_depth, inst_colour = self.instrument_layer(pose, d, cylinders, light, exposure)
        cover = np.where(inst_depth < s, cover, 0.0).astype(np.float32)
        inst = cover >= 0.5
        if cover.any():
            mult *= (1.0 - cover)[..., None]
            add = add * (1.0 - cover)[..., None] + inst_colour * cover[..., None]
        # Smoke: a drifting, thickening haze in front of everything.
        smoke = self._smoke(effects)
        if smoke is not None:
            mult *= (1.0 - smoke)[..., None]
            haze = exposure * np.array([185.0, 190.0, 196.0], np.float32)
            add = add * (1.0 - smoke)[..., None] + smoke[..., None] * haze
        else:
            smoke = np.zeros_like(s)
        tmap = np.stack([(u - tf.u0) / tf.texel_mm, (v - tf.v0) / tf.texel_mm], -1).astype(np.float32)
        albedo = cv2.remap(tex, self.upsample(tmap), None, cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_REFLECT_101)
        # Full-resolution compositing in integers (saturating, like a sensor): albedo x shading in
        # 1/4096 steps, plus the additive light (highlights, instrument, smoke) in grey levels.
        mult16 = np.clip(np.rint(mult * MULT_ONE), 0, 65535).astype(np.uint16)
        add8 = np.clip(np.rint(add), 0, 255).astype(np.uint8)
        image = cv2.multiply(albedo, self.upsample(mult16), scale=1.0 / MULT_ONE, dtype=cv2.CV_8U)
        image = cv2.add(image, self.upsample(add8))
        image = _motion_blur(image, effects.blur_px)
        if effects.noise_sigma > 0:
            up, down = self._noise_banks(effects.noise_sigma)
            ox, oy = effects.noise_offset
            window = (slice(oy, oy + self.rig.height), slice(ox, ox + self.rig.width))
            image = cv2.subtract(cv2.add(image, up[window]), down[window])
        depth = None
        if want_depth:
            depth = self.upsample(s)
            if inst.any():
                # Instrument depth: each node off the instrument takes its nearest instrument
                # neighbour's depth so that the bilinear upsampling never mixes with "no hit".
                inst_d = np.where(cover > 0, inst_depth, np.float32(1e6)).astype(np.float32)
                inst_d = cv2.erode(inst_d, np.ones((3, 3), np.uint8))
                cover_full = self.upsample(cover)
                depth = np.where(cover_full >= 0.5, self.upsample(inst_d), depth)
        return ViewBuffers(image=image, depth=depth, uv=np.stack([u, v], -1), tissue_depth=s,
                           instrument=inst, smoke=smoke)

    def _noise_banks(self, sigma: float):
        """Positive and negative parts (uint8) of the noise bank at ``sigma`` (rounded to 0.25)."""
        level = max(1, int(round(sigma * 4)))
        banks = self._noise_cache.get(level)
        if banks is None:
            noise = np.rint(self.noise_bank * (level / 4.0))
            banks = (np.clip(noise, 0, 255).astype(np.uint8), np.clip(-noise, 0, 255).astype(np.uint8))
            self._noise_cache[level] = banks
        return banks

    def _smoke(self, effects: Effects) -> Optional[np.ndarray]:
        if effects.smoke_density <= 0:
            return None
        gh, gw = self.rays_cam.shape[:2]
        t = effects.smoke_time_s
        n = self.smoke_noise.shape[0]
        xs, ys = np.meshgrid(np.arange(gw, dtype=np.float32), np.arange(gh, dtype=np.float32))
        scale = n / (1.5 * gw)
        a = cv2.remap(self.smoke_noise, xs * scale + 9.0 * t, ys * scale - 5.0 * t, cv2.INTER_LINEAR,
                      borderMode=cv2.BORDER_WRAP)
        b = cv2.remap(self.smoke_noise, xs * (2.3 * scale) - 17.0 * t + 100, ys * (2.3 * scale) + 11.0 * t,
                      cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
        return np.clip(effects.smoke_density * (0.3 + 0.9 * (0.65 * a + 0.35 * b)), 0.0, 1.0
                       ).astype(np.float32)


def _light_terms(points, normal, eye, light, shininess: int):
    """Diffuse (with inverse-square fall-off) and specular terms of a point light.

    ``points`` and ``normal`` are lists of three planes (x, y, z) of any one shape.
    """
    lx, ly, lz = (np.float32(light[k]) - points[k] for k in range(3))
    dist2 = lx * lx + ly * ly + lz * lz
    inv = 1.0 / np.sqrt(dist2)
    lx, ly, lz = lx * inv, ly * inv, lz * inv
    ex, ey, ez = (np.float32(eye[k]) - points[k] for k in range(3))
    inv = 1.0 / np.sqrt(ex * ex + ey * ey + ez * ez)
    hx, hy, hz = lx + ex * inv, ly + ey * inv, lz + ez * inv
    nx, ny, nz = normal
    n_l = np.maximum(nx * lx + ny * ly + nz * lz, 0.0)
    n_h = np.maximum((nx * hx + ny * hy + nz * hz) / np.sqrt(hx * hx + hy * hy + hz * hz), 0.0)
    # Inverse-square fall-off, capped close to the tip (the light guide is not a point source).
    falloff = np.float32(NOMINAL_DISTANCE_MM ** 2) / np.maximum(dist2, np.float32(NEAREST_LIGHT_MM ** 2))
    spec = _power(n_h, shininess) * falloff * (n_l > 0)
    return (n_l * falloff).astype(np.float32), spec.astype(np.float32)


def _power(x: np.ndarray, exponent: int) -> np.ndarray:
    """x ** exponent for a whole exponent, by repeated squaring (much faster than np.power)."""
    result = None
    base = x
    while exponent:
        if exponent & 1:
            result = base if result is None else result * base
        exponent >>= 1
        if exponent:
            base = base * base
    return np.ones_like(x) if result is None else result


def _shade(points, normal, eye, light, albedo, specular, shininess, ambient):
    """BGR colour (N, 3) of lit points (N, 3) with unit normals (N, 3) of a uniform material."""
    diffuse, spec = _light_terms(list(points.T), list(normal.T), eye, light, int(shininess))
    return (albedo * (ambient + (1 - ambient) * diffuse)[:, None]
            + 255.0 * specular * spec[:, None]).astype(np.float32)


def _line_kernel(bx: float, by: float) -> np.ndarray:
    """Normalised kernel averaging along the segment from -(bx, by)/2 to +(bx, by)/2 (pixels)."""
    length = float(np.hypot(bx, by))
    size = int(np.ceil(length)) | 1
    kernel = np.zeros((size, size), np.float32)
    c = size // 2
    n = max(2, int(np.ceil(length * 2)))
    for k in range(n + 1):
        f = k / n - 0.5
        x, y = c + f * bx, c + f * by
        x0, y0 = int(np.floor(x)), int(np.floor(y))
        fx, fy = x - x0, y - y0
        for dx, dy, w in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy),
                          (1, 1, fx * fy)):
            if 0 <= x0 + dx < size and 0 <= y0 + dy < size:
                kernel[y0 + dy, x0 + dx] += w
    return kernel / kernel.sum()


def _motion_blur(image: np.ndarray, blur_px) -> np.ndarray:
    """Average along the image motion during the exposure, if it is > 1.5 px.

    Beyond 9 px the box is replaced by two passes of a box 1/sqrt(2) as long (same spread, a
    smoother profile): OpenCV's direct filtering is much faster than its DFT path for big kernels.
    """
    bx, by = float(blur_px[0]), float(blur_px[1])
    length = float(np.hypot(bx, by))
    if length < 1.5:
        return image
    passes = 1 if length <= 9.0 else 2
    kernel = _line_kernel(bx / np.sqrt(passes), by / np.sqrt(passes))
    for _ in range(passes):
        image = cv2.filter2D(image, -1, kernel, borderType=cv2.BORDER_REFLECT_101)
    return image

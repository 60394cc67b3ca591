"""The bundled FLAME-compatible head: procedural, deterministic, our own code only.

No licensed data is used anywhere: the surface is a superquadric skull blended into a neck tube,
shaped by smooth analytic features (nose, brows, eye sockets, cheeks, lips, chin, ears), with two
eyeball spheres, a mouth slit that opens with the jaw, and the FLAME joint tree
(0 global, 1 neck, 2 jaw, 3 eye_left, 4 eye_right). The frame is FLAME's: metres, y up, the face
looks along +z, the subject's left is +x.

Vertex layout (``V`` = 5460):

- ``[0]`` the top pole, then ``N_ROWS × N_COLS`` skin rings from the crown down to the open neck
  bottom (ring ``i``, column ``j`` at ``1 + i·N_COLS + j``; column ``N_COLS/2`` faces +z);
- the lower-lip copies of the mouth-slit vertices (the slit is cut along one ring);
- the left eyeball, then the right eyeball (lat-long spheres whose poles lie on ±z).

Everything here is evaluated once per process (:func:`bundled_arrays` is cached).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

N_COLS = 80                      # columns around the head (even: mirror symmetric in x)
N_ROWS = 64                      # skin rings below the top pole
EYE_ROWS, EYE_COLS = 10, 16      # eyeball lat-long resolution (rings between the poles)
EYE_RADIUS = 0.0125              # m
N_SHAPE_MAX, N_EXPR_MAX = 300, 100
SEED = 20260613                  # fixes the generated components (deterministic)

SKULL_CENTER = np.array([0.0, 0.028, -0.012])
SKULL_AXES = np.array([0.077, 0.104, 0.098])   # half-axes x, y, z (m)
NECK_CENTER_Z, NECK_RADII = -0.02, np.array([0.055, 0.058])
NECK_BOTTOM_Y = -0.20
MOUTH_Y, MOUTH_HALF_WIDTH = -0.040, 0.023
EYE_X, EYE_Y = 0.032, 0.030
HINGE = np.array([0.0, -0.008, -0.018])        # where the jaw joint is regressed to


# ------------------------------------------------------------------------ smooth helpers

def smoothstep(e0, e1, x):
    """0 below e0, 1 above e1 (or reversed when e0 > e1), C¹ in between."""
    t = np.clip((np.asarray(x, dtype=np.float64) - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def gauss(p, center, sigma):
    """Anisotropic Gaussian bump exp(-½ Σ((p-c)/σ)²); p [N,3]; axes with σ=inf are ignored."""
    d = (p - np.asarray(center)) / np.asarray(sigma, dtype=np.float64)
    return np.exp(-0.5 * np.sum(d * d, axis=-1))


def _mirror(fn, p):
    """Symmetric bump: fn evaluated at (|x|, y, z)."""
    q = p.copy()
    q[:, 0] = np.abs(q[:, 0])
    return fn(q)


# ------------------------------------------------------------------------ base surface

def _column_angles() -> np.ndarray:
    """Azimuth φ per column [N_COLS]; φ=0 faces +z; denser at the front (the face)."""
    s = 2.0 * np.arange(N_COLS) / N_COLS - 1.0           # [-1, 1): s=0 is the front
    a = 0.42                                             # front spacing relative to uniform
    return np.pi * s * (a + (1.0 - a) * s * s)


def _row_params() -> tuple[np.ndarray, np.ndarray]:
    """Per ring: skull polar angle θ (from +y) and neck blend weight w (0 skull, 1 neck)."""
    from scipy.interpolate import PchipInterpolator

    t = np.arange(1, N_ROWS + 1) / N_ROWS
    # ring fraction -> polar angle: the face (θ ≈ 55°…150°) gets most of the rings
    knots_t = [0.0, 0.17, 0.72, 0.82, 1.0]
    knots_th = np.radians([0.0, 52.0, 150.0, 163.0, 175.0])
    theta = PchipInterpolator(knots_t, knots_th)(t)
    w = smoothstep(0.66, 0.86, t)
    return theta, w


def _skull_point(theta, phi):
    """Ellipsoid point with a forward, downward lower face (the muzzle and chin)."""
    def spow(t, e):  # signed power: e < 1 makes the superquadric boxier (a flatter face)
        return np.sign(t) * np.abs(t) ** e

    e_lon = 1.0 - 0.3 * np.clip(np.cos(phi), 0.0, 1.0)     # boxy at the front, round at the back
    e_lat = 1.0 - 0.15 * np.clip(np.cos(phi), 0.0, 1.0)
    st, ct = spow(np.sin(theta), e_lat), spow(np.cos(theta), e_lat)
    x = SKULL_AXES[0] * st * spow(np.sin(phi), e_lon)
    y = SKULL_AXES[1] * ct
    z = SKULL_AXES[2] * st * spow(np.cos(phi), e_lon)
    front = np.clip(np.cos(phi), 0.0, 1.0) ** 3
    lower = smoothstep(np.radians(80), np.radians(125), theta) * (
        1.0 - 0.6 * smoothstep(np.radians(148), np.radians(170), theta))
    z = z + 0.016 * front * lower                       # muzzle forward
    y = y - 0.012 * front * smoothstep(np.radians(110), np.radians(150), theta)  # longer chin
    x = x * (1.0 - 0.12 * smoothstep(np.radians(100), np.radians(150), theta))   # jaw taper
    x = x * (1.0 + 0.07 * smoothstep(np.radians(70), np.radians(25), theta))     # broad crown
    return np.stack([x, y, z], axis=-1) + SKULL_CENTER


def _neck_point(y, phi):
    x = NECK_RADII[0] * np.sin(phi)
    z = NECK_CENTER_Z + NECK_RADII[1] * np.cos(phi)
    return np.stack([x, np.broadcast_to(y, x.shape), z], axis=-1)


def _base_rings() -> np.ndarray:
    """Skin ring positions before features [N_ROWS, N_COLS, 3]."""
    theta, w = _row_params()
    phi = _column_angles()
    th, ph = np.meshgrid(theta, phi, indexing="ij")
    skull = _skull_point(th, ph)
    # the neck starts at the skull ring where the blend starts and runs down to the bottom
    i0 = int(np.argmax(w > 0.0))
    y_start = float(np.mean(skull[i0, :, 1]))
    t = np.clip((np.arange(N_ROWS) - i0) / (N_ROWS - 1 - i0), 0.0, 1.0)
    neck_y = y_start + (NECK_BOTTOM_Y - y_start) * t
    neck = _neck_point(neck_y[:, None], ph)
    return skull * (1.0 - w)[:, None, None] + neck * w[:, None, None]


# ------------------------------------------------------------------------ features

def _front(p):
    """1 on the face side (z ahead of the skull centre), 0 behind."""
    return smoothstep(-0.01, 0.03, p[:, 2] - SKULL_CENTER[2])


def _eye_almond(p, side):
    """1 inside the eye opening of one eye (side = ±1), smooth falloff at the lid margin."""
    dx = (p[:, 0] - side * EYE_X) / 0.016
    dy = (p[:, 1] - EYE_Y - 0.0015 * (p[:, 0] * side - EYE_X) / 0.016) / 0.0075
    rho = np.sqrt(dx * dx + dy * dy)
    return smoothstep(1.0, 0.7, rho) * _front(p)


def feature_offsets(p: np.ndarray) -> dict[str, np.ndarray]:
    """Named feature displacements [N,3] (metres) of base skin points p [N,3]."""
    x, y = p[:, 0], p[:, 1]
    front = _front(p)
    ez = np.array([0.0, 0.0, 1.0])
    out = {}
    # nose: a ridge that grows from the bridge to the tip, then the base and the wings
    ridge_t = smoothstep(0.042, -0.006, y)
    ridge = (0.006 + 0.026 * ridge_t ** 1.3) * smoothstep(-0.021, -0.009, y)
    sig_x = 0.0062 + 0.0055 * ridge_t
    nose = ridge * np.exp(-0.5 * (x / sig_x) ** 2) * smoothstep(0.045, 0.032, y)
    wings = 0.008 * _mirror(lambda q: gauss(q, [0.015, -0.013, 0], [0.0055, 0.0055, np.inf]), p)
    out["nose"] = (nose + wings)[:, None] * front[:, None] * ez
    out["brows"] = (0.006 * _mirror(lambda q: gauss(q, [0.034, 0.047, 0], [0.022, 0.006, np.inf]), p)
                    )[:, None] * front[:, None] * ez
    socket = 0.010 * (_eye_almond(p, 1.0) + _eye_almond(p, -1.0)) + 0.004 * _mirror(
        lambda q: gauss(q, [EYE_X, EYE_Y, 0], [0.016, 0.011, np.inf]), p)
    out["eye_sockets"] = -socket[:, None] * front[:, None] * ez
    out["cheeks"] = (0.007 * _mirror(lambda q: gauss(q, [0.045, 0.002, 0], [0.014, 0.013, np.inf]), p)
                     )[:, None] * front[:, None] * ez
    lip_x = np.exp(-0.5 * (x / 0.017) ** 4)
    lips = 0.0055 * lip_x * (gauss(p, [0, MOUTH_Y + 0.006, 0], [np.inf, 0.0045, np.inf])
                             + gauss(p, [0, MOUTH_Y - 0.007, 0], [np.inf, 0.005, np.inf]))
    out["lips"] = lips[:, None] * front[:, None] * ez
    out["chin"] = (0.007 * gauss(p, [0, -0.083, 0], [0.016, 0.011, np.inf]))[:, None] * front[:, None] * ez
    # ears: flat flaps on the sides, pushed out in ±x
    ear = _mirror(lambda q: gauss(q, [0.07, 0.018, -0.018], [np.inf, 0.022, 0.011]), p)
    ear = ear * smoothstep(0.05, 0.068, np.abs(x))
    out["ears"] = (0.016 * ear * np.sign(x))[:, None] * np.array([1.0, 0.0, 0.0])
    return out


# ------------------------------------------------------------------------ topology

def _mouth_columns(rings: np.ndarray, row: int) -> np.ndarray:
    """Columns of ring ``row`` inside the mouth slit (strictly between the two corners)."""
    x, z = rings[row, :, 0], rings[row, :, 2]
    return np.nonzero((np.abs(x) < MOUTH_HALF_WIDTH) & (z > 0.0))[0]


def _skin_faces(mouth_row: int, mouth_cols: np.ndarray, lower_idx: dict[int, int]):
    """Skin triangles (vertex and UV indices); the mouth slit uses the lower copies below it."""
    def vid(i, j):
        return 1 + i * N_COLS + (j % N_COLS)

    def uvid(i, j):  # UV grid has a seam column: N_COLS + 1 per ring, after the pole fan
        return N_COLS + i * (N_COLS + 1) + j

    f, fuv = [], []
    for j in range(N_COLS):                       # pole fan
        f.append([0, vid(0, j), vid(0, j + 1)])
        fuv.append([j, uvid(0, j), uvid(0, j + 1)])
    for i in range(N_ROWS - 1):
        for j in range(N_COLS):
            a, b, c, d = vid(i, j), vid(i, j + 1), vid(i + 1, j), vid(i + 1, j + 1)
            if i == mouth_row:                    # faces below the slit take the lower copies
                a = lower_idx.get(j % N_COLS, a)
                b = lower_idx.get((j + 1) % N_COLS, b)
            ua, ub, uc, ud = uvid(i, j), uvid(i, j + 1), uvid(i + 1, j), uvid(i + 1, j + 1)
            f += [[a, d, b], [a, c, d]]               # outward normals
            fuv += [[ua, ud, ub], [ua, uc, ud]]
    return np.array(f, dtype=np.int64), np.array(fuv, dtype=np.int64)


def _skin_uv() -> np.ndarray:
    """UVs of the skin: the pole fan, then rings with a seam column (u=0 and u=1 at the back)."""
    pole = np.stack([(np.arange(N_COLS) + 0.5) / N_COLS, np.ones(N_COLS)], axis=-1)
    u = np.arange(N_COLS + 1) / N_COLS
    v = 1.0 - 0.75 * np.arange(1, N_ROWS + 1) / N_ROWS        # 1 at the crown, 0.25 at the neck
    uu, vv = np.meshgrid(u, v)
    return np.concatenate([pole, np.stack([uu.ravel(), vv.ravel()], axis=-1)])


def _eyeball(center: np.ndarray, uv_origin: tuple[float, float]):
    """A lat-long sphere with poles on ±z; returns (verts, faces, uv, f_uv) with local indices.

    UV: an azimuthal map in a 0.25 × 0.25 square, the front pole (the pupil) at its centre and
    the back pole on the square's inscribed circle.
    """
    psi = np.pi * np.arange(1, EYE_ROWS + 1) / (EYE_ROWS + 1)   # from the front pole
    beta = 2.0 * np.pi * np.arange(EYE_COLS) / EYE_COLS
    ps, be = np.meshgrid(psi, beta, indexing="ij")
    ring = np.stack([np.sin(ps) * np.cos(be), np.sin(ps) * np.sin(be), np.cos(ps)], -1).reshape(-1, 3)
    verts = np.concatenate([[[0, 0, 1]], ring, [[0, 0, -1]]]) * EYE_RADIUS + center
    back = 1 + EYE_ROWS * EYE_COLS

    def vid(i, j):
        return 1 + i * EYE_COLS + (j % EYE_COLS)

    f = []
    for j in range(EYE_COLS):
        f.append([0, vid(0, j), vid(0, j + 1)])
        f.append([back, vid(EYE_ROWS - 1, j + 1), vid(EYE_ROWS - 1, j)])
    for i in range(EYE_ROWS - 1):
        for j in range(EYE_COLS):
            a, b, c, d = vid(i, j), vid(i, j + 1), vid(i + 1, j), vid(i + 1, j + 1)
            f += [[a, c, d], [a, d, b]]
    f = np.array(f, dtype=np.int64)
    # UV per vertex except the back pole, which gets one UV per column (on the circle)
    r = 0.125 * np.concatenate([[0.0], ps.ravel() / np.pi])
    ang = np.concatenate([[0.0], be.ravel()])
    cx, cy = uv_origin[0] + 0.125, uv_origin[1] + 0.125
    uv = np.stack([cx + r * np.cos(ang), cy + r * np.sin(ang)], -1)
    back_uv = np.stack([cx + 0.125 * np.cos(beta + np.pi / EYE_COLS),
                        cy + 0.125 * np.sin(beta + np.pi / EYE_COLS)], -1)
    uv = np.concatenate([uv, back_uv])
    f_uv = f.copy()
    rows = np.nonzero(f[:, 0] == back)[0]
    f_uv[rows, 0] = back + np.arange(EYE_COLS)               # one back-pole UV per fan triangle
    return verts, f, uv, f_uv


# ------------------------------------------------------------------------ assembly

def _mirror_index(n_skin_rings: int) -> np.ndarray:
    """Index of the x-mirrored vertex for the pole and ring vertices."""
    i = np.arange(n_skin_rings) // N_COLS
    j = np.arange(n_skin_rings) % N_COLS
    return np.concatenate([[0], 1 + i * N_COLS + (N_COLS - j) % N_COLS])


def _pair_weights(v: np.ndarray, mirror: np.ndarray, target, k: int = 4) -> np.ndarray:
    """J_regressor row: k ring vertices nearest ``target`` (x>0) and their mirrors, equal weights.

    The mean of mirrored pairs lies exactly on the symmetry plane x = 0.
    """
    n = len(mirror)
    d = np.linalg.norm(v[:n] - np.asarray(target), axis=1)
    d[v[:n, 0] <= 0.0] = np.inf
    near = np.argsort(d)[:k]
    row = np.zeros(len(v))
    row[near] += 0.5 / k
    row[mirror[near]] += 0.5 / k
    return row


def _skin_weights(v: np.ndarray, skin: slice, slit_upper, slit_lower) -> np.ndarray:
    """Skinning weights [V,5] of the skin (eyeballs are set by the caller)."""
    x, y, z = v[:, 0], v[:, 1], v[:, 2]
    head = smoothstep(-0.055, 0.01, y + 0.085 + 0.25 * z)        # tilted head/neck boundary
    z_m = 0.09
    d = (MOUTH_Y + (z_m - z) * 0.30) - y                        # > 0 below the mouth-hinge line
    width = 0.0016 + 0.30 * np.maximum(np.abs(x) - 0.5 * MOUTH_HALF_WIDTH, 0.0)
    jaw = smoothstep(-width, width, d) * smoothstep(-0.03, 0.005, z - HINGE[2])
    jaw[slit_upper] = 0.0
    # the lower lip follows the jaw fully at the centre, less towards the corners (an oval opening)
    jaw[slit_lower] = smoothstep(1.1 * MOUTH_HALF_WIDTH, 0.25 * MOUTH_HALF_WIDTH, np.abs(x[slit_lower]))
    w = np.zeros((len(v), 5))
    w[:, 0] = 1.0 - head
    w[:, 2] = head * jaw
    w[:, 1] = head - w[:, 2]
    w[~skin] = 0.0
    return w


def _radial(p, center_z):
    r = np.stack([p[:, 0], np.zeros(len(p)), p[:, 2] - center_z], -1)
    return r / np.maximum(np.linalg.norm(r, axis=1, keepdims=True), 1e-9)


def _random_fields(p, n, scale, mask, rng, n_bumps=4):
    """``n`` smooth random displacement fields [n, N, 3] (sums of Gaussian bumps), decaying."""
    out = np.zeros((n, len(p), 3))
    for k in range(n):
        amp = scale / (1.0 + k / 20.0)
        for _ in range(n_bumps):
            c = p[rng.integers(len(p))]
            sigma = rng.uniform(0.015, 0.05)
            direction = rng.normal(size=3)
            direction /= np.linalg.norm(direction)
            out[k] += amp * gauss(p, c, [sigma] * 3)[:, None] * direction
        out[k] *= mask[:, None]
    return out


def _shape_fields(p, feats, head, n_random, rng):
    """Shape displacement fields [S, N, 3] at points p (skin + eye centres); first named ones."""
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    c = SKULL_CENTER
    zero = np.zeros(len(p))
    front = _front(p)
    named = {
        "head_width": np.stack([0.05 * x * head, zero, zero], -1),
        "head_length": np.stack([zero, zero, 0.05 * (z - c[2]) * head], -1),
        "head_height": np.stack([zero, 0.06 * (y - c[1]) * smoothstep(c[1] - 0.04, c[1] + 0.02, y), zero], -1),
        "jaw_width": np.stack([0.10 * x * smoothstep(0.0, -0.06, y) * head, zero, zero], -1),
        "face_length": np.stack([zero, -0.008 * smoothstep(0.0, -0.08, y) * front * head, zero], -1),
        "nose_size": 0.3 * feats["nose"],
        "nose_width": np.stack([0.15 * x * gauss(p, [0, -0.005, 0], [0.02, 0.02, np.inf]) * front, zero, zero], -1),
        "cheek_fullness": 0.004 * (_mirror(lambda q: gauss(q, [0.05, -0.02, 0], [0.015, 0.018, np.inf]), p)
                                   * front)[:, None] * _radial(p, c[2]),
        "forehead_slope": np.stack([zero, zero, -0.006 * smoothstep(0.04, 0.12, y) * front], -1),
        "neck_thickness": 0.06 * (1.0 - head)[:, None] * np.stack([x, zero, z - NECK_CENTER_Z], -1),
        "eye_spacing": np.stack([0.003 * np.sign(x) * _mirror(
            lambda q: gauss(q, [EYE_X, EYE_Y, 0], [0.02, 0.02, np.inf]), p) * front, zero, zero], -1),
        "chin_protrusion": np.stack([zero, zero, 0.005 * gauss(p, [0, -0.08, 0], [0.02, 0.015, np.inf]) * front], -1),
        "brow_ridge": 0.5 * feats["brows"],
        "ear_size": 0.3 * feats["ears"],
    }
    fields = np.stack(list(named.values()))
    rand = _random_fields(p, n_random, 0.0025, head, rng)
    return list(named), np.concatenate([fields, rand])


def _expr_fields(p, feats, face_w, n_random, rng):
    """Expression displacement fields [E, N, 3] at skin points p; first named ones."""
    x, y = p[:, 0], p[:, 1]
    zero = np.zeros(len(p))
    sx = np.sign(x)
    corners = _mirror(lambda q: gauss(q, [MOUTH_HALF_WIDTH + 0.002, MOUTH_Y, 0], [0.011, 0.011, np.inf]), p)
    brow = _mirror(lambda q: gauss(q, [0.032, 0.05, 0], [0.025, 0.012, np.inf]), p)
    lips = gauss(p, [0, MOUTH_Y, 0], [0.02, 0.012, np.inf])
    upper = smoothstep(MOUTH_Y - 0.001, MOUTH_Y + 0.004, y)
    almond = _eye_almond(p, 1.0) + _eye_almond(p, -1.0)
    cheek = _mirror(lambda q: gauss(q, [0.04, -0.025, 0], [0.016, 0.016, np.inf]), p)
    nose_side = _mirror(lambda q: gauss(q, [0.012, -0.0, 0], [0.008, 0.012, np.inf]), p)
    named = {
        "smile": np.stack([0.004 * sx * corners, 0.006 * corners + 0.002 * cheek, -0.003 * corners], -1),
        "brow_raise": np.stack([zero, 0.006 * brow, 0.001 * brow], -1),
        # closes both eyes: undoes the socket inside the lid opening, with 0.5 mm to spare
        "eye_close": -feats["eye_sockets"] * (almond > 1e-6)[:, None] * np.minimum(almond * 3, 1.0)[:, None]
        + np.stack([zero, zero, 0.0005 * np.minimum(almond * 3, 1.0)], -1),
        "lip_press": np.stack([zero, 0.002 * lips * (1 - 2 * upper) * -1, -0.003 * lips], -1),
        "mouth_pucker": np.stack([-0.25 * x * lips, zero, 0.008 * lips], -1),
        "frown": np.stack([-0.003 * sx * brow, -0.004 * brow, 0.001 * brow], -1),
        "cheek_puff": 0.005 * cheek[:, None] * _radial(p, SKULL_CENTER[2]),
        "mouth_wide": np.stack([0.005 * sx * corners, zero, -0.002 * corners], -1),
        "sneer": np.stack([zero, 0.003 * nose_side + 0.002 * lips * upper, 0.001 * nose_side], -1),
        "eye_wide": 0.3 * feats["eye_sockets"] * (almond > 1e-6)[:, None] * np.minimum(almond * 3, 1.0)[:, None],
    }
    fields = np.stack(list(named.values())) * face_w[None, :, None]
    rand = _random_fields(p, n_random, 0.002, face_w, rng)
    return list(named), np.concatenate([fields, rand])


def _pose_fields(p, w, rng):
    """Pose correctives [V,3,36] (FLAME file layout): small smooth fields for neck and jaw."""
    V = len(p)
    skin = _below_hairline(p) * (w[:, 3] + w[:, 4] == 0)   # scalp and eyeballs: no correctives
    neck_region = gauss(p, [0, -0.07, -0.01], [0.06, 0.03, 0.06]) * skin
    jaw_region = (w[:, 2] * (1.0 - w[:, 2]) * 4.0 + gauss(p, [0, -0.095, 0.04], [0.04, 0.02, 0.03])) * skin
    out = np.zeros((V, 3, 36))
    for k, (region, scale) in enumerate([(neck_region, 0.004), (jaw_region, 0.003)]):
        fields = _random_fields(p, 9, scale, region, rng, n_bumps=2)   # [9, V, 3]
        out[:, :, 9 * k:9 * k + 9] = np.transpose(fields, (1, 2, 0))
    return out                                                       # eyes (18 entries): zero


@dataclass
class _Mesh:
    """The assembled bundled mesh before its components: vertices, faces, UVs, bookkeeping."""

    v: np.ndarray            # [V, 3]
    f: np.ndarray            # [F, 3]
    uv: np.ndarray           # [V_uv, 2]
    f_uv: np.ndarray         # [F, 3]
    n_skin: int              # skin vertices come first, then the two eyeballs
    feats: dict              # feature offsets of the skin vertices
    slit_upper: np.ndarray   # skin vertex ids above the mouth slit
    slit_lower: np.ndarray   # their lower-lip copies
    eye_centers: np.ndarray  # [2, 3] left, right

    @property
    def skin(self) -> np.ndarray:
        return self.v[:self.n_skin]

    def eye_mask(self, side: int) -> np.ndarray:
        """bool [V] of the left (0) or right (1) eyeball."""
        n_eye = (len(self.v) - self.n_skin) // 2
        idx = np.arange(len(self.v)) - self.n_skin
        return (idx >= side * n_eye) & (idx < (side + 1) * n_eye)


def _skin_with_slit():
    """Skin vertices with the mouth slit cut (lower-lip copies appended), faces, UVs, features."""
    rings = _base_rings()
    base = np.concatenate([_skull_point(np.zeros(1), np.zeros(1)), rings.reshape(-1, 3)])
    feats = feature_offsets(base)
    skin = base + sum(feats.values())
    # the slit runs along the ring closest to MOUTH_Y at the front column
    mouth_row = int(np.argmin(np.abs(skin[1 + np.arange(N_ROWS) * N_COLS + N_COLS // 2, 1] - MOUTH_Y)))
    cols = _mouth_columns(skin[1:].reshape(N_ROWS, N_COLS, 3), mouth_row)
    upper = 1 + mouth_row * N_COLS + cols
    lower = len(skin) + np.arange(len(cols))
    f, f_uv = _skin_faces(mouth_row, cols, dict(zip(cols.tolist(), lower.tolist())))
    feats = {k: np.concatenate([d, d[upper]]) for k, d in feats.items()}
    return np.concatenate([skin, skin[upper]]), f, _skin_uv(), f_uv, feats, upper, lower


def _assemble_mesh() -> _Mesh:
    """Skin plus two eyeballs placed behind the closed-lid surface (the skin without sockets)."""
    skin, f, uv, f_uv, feats, upper, lower = _skin_with_slit()
    lid = skin - feats["eye_sockets"]
    centers = []
    for side in (1.0, -1.0):
        near = np.argmin(np.hypot(lid[:, 0] - side * EYE_X, lid[:, 1] - EYE_Y) - 1e3 * (lid[:, 2] > 0))
        centers.append([side * EYE_X, EYE_Y, lid[near, 2] - EYE_RADIUS - 0.0012])
    verts, faces, uvs, fuvs = [skin], [f], [uv], [f_uv]
    n_v, n_uv = len(skin), len(uv)
    for c, origin in zip(centers, [(0.0, 0.0), (0.25, 0.0)]):
        ev, ef, euv, efuv = _eyeball(np.asarray(c), origin)
        verts.append(ev)
        faces.append(ef + n_v)
        uvs.append(euv)
        fuvs.append(efuv + n_uv)
        n_v, n_uv = n_v + len(ev), n_uv + len(euv)
    return _Mesh(np.concatenate(verts), np.concatenate(faces), np.concatenate(uvs),
                 np.concatenate(fuvs), len(skin), feats, upper, lower, np.array(centers))


def _rig(mesh: _Mesh):
    """Skinning weights [V,5] and J_regressor [5,V]."""
    v = mesh.v
    is_skin = np.arange(len(v)) < mesh.n_skin
    eye_l, eye_r = mesh.eye_mask(0), mesh.eye_mask(1)
    weights = _skin_weights(v, is_skin, mesh.slit_upper, mesh.slit_lower)
    weights[eye_l, 3] = 1.0
    weights[eye_r, 4] = 1.0
    mirror = _mirror_index(N_ROWS * N_COLS)
    J_reg = np.zeros((5, len(v)))
    J_reg[0] = _pair_weights(v, mirror, [0.055, -0.15, -0.02])
    J_reg[1] = _pair_weights(v, mirror, [0.056, -0.065, -0.02])
    J_reg[2] = _pair_weights(v, mirror, [0.075, HINGE[1], HINGE[2]])
    J_reg[3, eye_l] = 1.0 / eye_l.sum()
    J_reg[4, eye_r] = 1.0 / eye_r.sum()
    return weights, J_reg


def _components(mesh: _Mesh, weights: np.ndarray, rng):
    """shapedirs [V,3,400] (eyeballs follow their centre rigidly), names, posedirs [V,3,36]."""
    n_skin, n_eye = mesh.n_skin, (len(mesh.v) - mesh.n_skin) // 2
    head = weights[:n_skin, 1] + weights[:n_skin, 2]
    p_all = np.concatenate([mesh.skin, mesh.eye_centers])
    feats_all = {k: np.concatenate([d, np.zeros((2, 3))]) for k, d in mesh.feats.items()}
    shape_names, S = _shape_fields(p_all, feats_all, np.concatenate([head, [1.0, 1.0]]),
                                   N_SHAPE_MAX - 14, rng)
    S = np.concatenate([S[:, :n_skin], np.repeat(S[:, n_skin:n_skin + 1], n_eye, 1),
                        np.repeat(S[:, n_skin + 1:], n_eye, 1)], axis=1)
    expr_names, E = _expr_fields(mesh.skin, mesh.feats, _soft_face(mesh.skin), N_EXPR_MAX - 10, rng)
    E = np.concatenate([E, np.zeros((len(E), 2 * n_eye, 3))], axis=1)     # eyeballs: no expressions
    shapedirs = np.transpose(np.concatenate([S, E]), (1, 2, 0))
    return shapedirs, shape_names, expr_names, _pose_fields(mesh.v, weights, rng)


@lru_cache(maxsize=1)
def bundled_arrays() -> dict:
    """The bundled head in the official FLAME key layout, plus UVs, regions and names.

    Keys: ``v_template [V,3]``, ``f [F,3]``, ``shapedirs [V,3,400]`` (300 shape then 100
    expression), ``posedirs [V,3,36]``, ``J_regressor [5,V]``, ``weights [V,5]``,
    ``kintree_table [2,5]``, ``uv [V_uv,2]``, ``f_uv [F,3]``, ``regions`` (name → bool [V]),
    ``shape_names``, ``expr_names`` (the named leading components). Arrays are read-only.
    """
    rng = np.random.default_rng(SEED)
    mesh = _assemble_mesh()
    weights, J_reg = _rig(mesh)
    shapedirs, shape_names, expr_names, posedirs = _components(mesh, weights, rng)
    is_skin = np.arange(len(mesh.v)) < mesh.n_skin
    regions = _regions(mesh.v, mesh.skin, mesh.feats, is_skin, mesh.eye_mask(0), mesh.eye_mask(1), weights)
    # the scalp moves rigidly (hair roots follow head_transform): no correctives there
    assert not np.any(posedirs[regions["scalp"]]) and not np.any(posedirs[~is_skin])
    out = dict(
        v_template=mesh.v, f=mesh.f, shapedirs=shapedirs, posedirs=posedirs,
        J_regressor=J_reg, weights=weights,
        kintree_table=np.array([[-1, 0, 1, 1, 1], [0, 1, 2, 3, 4]], dtype=np.int64),
        uv=mesh.uv, f_uv=mesh.f_uv, regions=regions,
        shape_names=shape_names, expr_names=expr_names,
    )
    for a in list(out.values()) + list(regions.values()):
        if isinstance(a, np.ndarray):
            a.setflags(write=False)
    return out


def _hairline(p):
    """(elevation above the hairline in degrees, azimuth |φ| in degrees) of points p [N,3].

    The hairline is high at the front (40°) and low at the nape (−42°), seen from the skull
    centre; the scalp is where the first value is ≥ 0.
    """
    rel = p - SKULL_CENTER
    el = np.degrees(np.arctan2(rel[:, 1], np.hypot(rel[:, 0], rel[:, 2])))
    az = np.degrees(np.abs(np.arctan2(rel[:, 0], rel[:, 2])))
    line = np.interp(az, [0, 35, 60, 80, 100, 125, 180], [40, 36, 24, 20, 16, -15, -42])
    return el - line, az


def _below_hairline(p):
    """Smooth weight, exactly 0 on the scalp and 1 from 6° below the hairline."""
    return smoothstep(0.0, -6.0, _hairline(p)[0])


def _soft_face(p):
    """Smooth weight of the face area (for expressions): front, below the hairline, above the neck."""
    return (_front(p) * _below_hairline(p) * smoothstep(-0.115, -0.09, p[:, 1])
            * smoothstep(0.072, 0.058, np.abs(p[:, 0])))


def _regions(v, skin, feats, is_skin, eye_l, eye_r, weights) -> dict[str, np.ndarray]:
    """Semantic vertex regions (bool [V]) from rest positions and the feature fields."""
    n = len(skin)
    pad = lambda m: np.concatenate([m, np.zeros(len(v) - n, bool)])  # noqa: E731
    above, az = _hairline(skin)
    mag = {k: np.linalg.norm(d, axis=1) for k, d in feats.items()}
    ears = mag["ears"] > 0.002
    scalp = (above >= 0.0) & ~ears & (weights[:n, 0] < 0.5)
    chin_line = np.interp(az, [0, 60, 95, 180], [-0.098, -0.078, -0.045, -0.045])
    face = ~scalp & ~ears & (az < 95) & (skin[:, 1] > chin_line)
    x, y = skin[:, 0], skin[:, 1]
    lips = face & (np.abs(x) < 0.027) & (y > MOUTH_Y - 0.014) & (y < MOUTH_Y + 0.011)
    nose = face & (mag["nose"] > 0.0015) & (y > MOUTH_Y + 0.011)
    brows = face & (mag["brows"] > 0.002) & (y > EYE_Y + 0.008)
    eyelids = face & (mag["eye_sockets"] > 0.003) & ~brows & ~nose
    neck = ~scalp & ~face & ~ears
    regions = {k: pad(m) for k, m in dict(scalp=scalp, face=face, lips=lips, nose=nose, brows=brows,
                                          eyelids=eyelids, neck=neck, ears=ears).items()}
    regions["eye_left"] = eye_l.copy()
    regions["eye_right"] = eye_r.copy()
    regions["skin"] = is_skin.copy()
    return regions

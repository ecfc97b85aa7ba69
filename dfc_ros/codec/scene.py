"""The scene decoder: quantized features -> the scene's parameters -> the camera's frames, drawn by
a differentiable soft rasterizer of the camera's known geometry (``sim/render.py``).

An MLP maps the 64 quantized numbers to, for each of the two stacked frames, the cart position
``x`` (m), the pole angle ``theta`` (rad) and two edge softnesses (how uncertain the code leaves
the position and the angle; the frame that minimises the expected squared error under that
uncertainty has blurred edges). :func:`rasterize` draws track, cart, pole and axle as
``Camera.render`` does (the same grey levels, sizes and painting order; a pixel is covered when
its centre lies within half a pixel of a shape, OpenCV's fill rule) with sigmoid edges, the
softness floor ``edge`` in pixels (annealed towards 0 in training: at 0.05 px and the true
state the drawn frames match ``Camera.render``'s to ~40 dB, tests/test_codec.py).

Only a window of the frame around the cart is drawn (cart and pole never leave it); the rest is
the camera's background, so decoding costs a few percent of a full-frame rasterizer.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from dfc_ros.sim.cartpole import POLE_HALF_LENGTH
from dfc_ros.sim.render import DEFAULT_CAMERA, Camera

N_LATENT = 64  # 8 features x 8 numbers
PARAMS = 4  # per frame: x, theta, log position softness, log angle softness
WINDOW_ROWS = (44, 144)  # rows drawn: the pole's top at its most upright to below the cart
WINDOW_COLS = 80  # columns drawn, centred on the cart (pole tip at |theta| <= 0.3 plus ~18 px)
POLE_ROWS = 80  # the window's first rows that the pole can cover (its foot is at the axle, row 118)
AXLE_ROWS = (68, 82)  # the window's rows that the axle can cover
HALF_PIXEL = 0.5  # OpenCV fills pixels whose centre is within half a pixel of the shape


class Geometry:
    """The camera's shapes in pixels (``Camera.render``'s arithmetic)."""

    def __init__(self, cam: Camera = DEFAULT_CAMERA):
        s = cam.scale
        self.cam = cam
        self.scale = s
        self.centre = cam.width / 2.0
        self.track_y = cam.track_row_frac * cam.height
        self.track_row = int(self.track_y)
        self.hw, self.hh = cam.cart_width_m * s / 2, cam.cart_height_m * s / 2
        self.pole_len = 2 * POLE_HALF_LENGTH * s
        self.pw = cam.pole_width_m * s / 2
        self.axle_r = int(self.pw * 16) / 16  # cv2.circle's radius in its 4 sub-pixel bits
        self.track, self.cart, self.pole, self.axle = (
            v / 255.0 for v in (cam.track_value, cam.cart_value, cam.pole_value, cam.axle_value))


def background(geo: Geometry, rows: slice | None = None) -> torch.Tensor:
    """The camera's background ``(H, W)`` in [0, 1] (its rows ``rows``)."""
    bg = torch.from_numpy(geo.cam.background()).float() / 255.0
    return bg if rows is None else bg[rows]


def window_origin(geo: Geometry, x: torch.Tensor) -> torch.Tensor:
    """First column (int64) of the drawn window for cart positions ``x`` (m), clipped to the frame."""
    cx = x * geo.scale + geo.centre
    return (cx.detach().round().long() - WINDOW_COLS // 2).clamp(0, geo.cam.width - WINDOW_COLS)


def rasterize(geo: Geometry, x: torch.Tensor, theta: torch.Tensor, soft_x: torch.Tensor, soft_theta: torch.Tensor,
              col0: torch.Tensor, edge: float) -> torch.Tensor:
    """Soft frames in the window: inputs of shape ``S`` (any), ``col0`` its windows' first columns;
    ``soft_x`` (px) and ``soft_theta`` (px per px along the pole) widen the edges beyond ``edge``.
    Returns ``S + (rows, WINDOW_COLS)`` pixels in [0, 1]."""
    r0, r1 = WINDOW_ROWS
    dev, dt = x.device, x.dtype
    ys = torch.arange(r0, r1, device=dev, dtype=dt)  # (R,)
    xs = col0.unsqueeze(-1).to(dt) + torch.arange(WINDOW_COLS, device=dev, dtype=dt)  # S + (C,)
    cx = (x * geo.scale + geo.centre).unsqueeze(-1)  # S + (1,)
    tau_x = (edge + soft_x).unsqueeze(-1)
    tau0 = edge
    # Track and cart: separable, rows x columns.
    col_in = torch.sigmoid((geo.hw + HALF_PIXEL - (xs - cx).abs()) / tau_x)  # S + (C,)
    row_in = torch.sigmoid((geo.hh + HALF_PIXEL - (ys - geo.track_y).abs()) / tau0)  # (R,)
    track = torch.zeros_like(ys)
    if r0 <= geo.track_row < r1:
        track[geo.track_row - r0] = geo.track
    cart = row_in.unsqueeze(-1) * col_in.unsqueeze(-2)  # S + (R, C)
    img = track.unsqueeze(-1) + (geo.cart - track.unsqueeze(-1)) * cart
    # Pole, in its rows: the pixel in the pole's frame (u along it from the axle, v across).
    ay = geo.track_y - geo.hh
    dx = (xs - cx).unsqueeze(-2)  # S + (1, C)
    dy = (ys[:POLE_ROWS] - ay).view(-1, 1)  # (P, 1)
    sin, cos = torch.sin(theta)[..., None, None], torch.cos(theta)[..., None, None]
    u = dx * sin - dy * cos
    v = dx * cos + dy * sin
    tau_v = tau_x.unsqueeze(-1) + soft_theta[..., None, None] * u.clamp_min(0)
    pole = (torch.sigmoid((u + HALF_PIXEL) / tau0) * torch.sigmoid((geo.pole_len + HALF_PIXEL - u) / tau0)
            * torch.sigmoid((geo.pw + HALF_PIXEL - v.abs()) / tau_v))
    top = img[..., :POLE_ROWS, :]
    top = top + (geo.pole - top) * pole
    # Axle, in its rows.
    a0, a1 = AXLE_ROWS
    mid = torch.cat([top, img[..., POLE_ROWS:, :]], -2)[..., a0:a1, :]
    da = (ys[a0:a1] - ay).view(-1, 1)
    r = torch.sqrt(dx.square() + da.square() + 1e-6)
    axle = torch.sigmoid((geo.axle_r + HALF_PIXEL - r) / tau_x.unsqueeze(-1))
    mid = mid + (geo.axle - mid) * axle
    rows = torch.cat([top, img[..., POLE_ROWS:, :]], -2)
    return torch.cat([rows[..., :a0, :], mid, rows[..., a1:, :]], -2)


class SceneDecoder(nn.Module):
    """``(N, F, D)`` quantized features -> ``(N, 2, H, W)`` frames in [0, 1] (``forward``), via
    ``params``: ``(N, 2, 4)`` = per frame x, theta, position and angle softness (theta from the cart's
    and the pole tip's x)."""

    edge: torch.Tensor  # () buffer: the edge softness floor in pixels (annealed while training)
    scale: torch.Tensor  # (4,) buffer: output scales (m, rad, softnesses)

    def __init__(self, hidden: int = 256, cam: Camera = DEFAULT_CAMERA):
        super().__init__()
        self.geo = Geometry(cam)
        self.net = nn.Sequential(nn.Linear(N_LATENT, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                                 nn.Linear(hidden, 2 * PARAMS))
        self.register_buffer("edge", torch.tensor(0.05))
        # Output scales: cart and pole tip x in metres over the track; softness starts at ~1 px.
        self.register_buffer("scale", torch.tensor([1.5, 1.5, 1.0, 1.0]))

    def raw(self, z: torch.Tensor) -> torch.Tensor:
        """``(N, F, D)`` -> ``(N, 2, 4)``: per frame the cart's and the pole tip's x (m), and the
        softness outputs before their activation. The tip, not the angle: both are positions the
        encoder sees (the angle is a relation between two places in the frame, slow to learn)."""
        return self.net(z.flatten(1)).view(-1, 2, PARAMS) * self.scale

    def params(self, z: torch.Tensor) -> torch.Tensor:
        """``(N, F, D)`` -> ``(N, 2, 4)``: x (m), theta (rad), position softness (px), angle softness
        (px per px along the pole), for the previous and the current frame."""
        return self.from_raw(self.raw(z))

    def from_raw(self, out: torch.Tensor) -> torch.Tensor:
        """``raw``'s outputs -> ``params``'."""
        theta = torch.asin(((out[..., 1] - out[..., 0]) / (2 * POLE_HALF_LENGTH)).clamp(-0.95, 0.95))
        soft = nn.functional.softplus(out[..., 2:] - 1.0) * torch.tensor([1.0, 0.05], device=out.device)
        return torch.cat([out[..., :1], theta.unsqueeze(-1), soft], -1)

    def windows(self, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Drawn windows ``(N, 2, rows, WINDOW_COLS)`` and their first columns ``(N, 2)``."""
        col0 = window_origin(self.geo, p[..., 0])
        return rasterize(self.geo, p[..., 0], p[..., 1], p[..., 2], p[..., 3], col0, float(self.edge)), col0

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        win, col0 = self.windows(self.params(z))
        return paste(self.geo, win, col0)


def paste(geo: Geometry, win: torch.Tensor, col0: torch.Tensor) -> torch.Tensor:
    """Windows ``(N, 2, rows, C)`` at columns ``col0`` ``(N, 2)`` -> full frames over the background."""
    r0, r1 = WINDOW_ROWS
    n = win.shape[0]
    full = background(geo).to(win).expand(n, 2, -1, -1).clone()
    idx = (col0.unsqueeze(-1) + torch.arange(WINDOW_COLS, device=win.device)).unsqueeze(-2).expand_as(win)
    full[:, :, r0:r1].scatter_(3, idx, win)
    return full


def window_mse(geo: Geometry, win: torch.Tensor, col0: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
    """Per-sample MSE ``(N,)`` of the full frames that ``paste(win, col0)`` makes against ``obs``
    ``(N, 2, H, W)``, without making them: outside the windows the frames are the background."""
    r0, r1 = WINDOW_ROWS
    bg = background(geo).to(obs)
    outside = (obs - bg).square_().sum((1, 2, 3))  # everything as background ... (no flatten: obs may be channels-last)
    idx = (col0.unsqueeze(-1) + torch.arange(WINDOW_COLS, device=obs.device)).unsqueeze(-2).expand_as(win)
    target = obs[:, :, r0:r1].gather(3, idx)
    bg_win = bg[r0:r1].expand(*win.shape[:2], -1, -1).gather(3, idx)
    inside = (win - target).square().flatten(1).sum(1) - (bg_win - target).square().flatten(1).sum(1)
    return (outside + inside) / math.prod(obs.shape[1:])  # ... then the windows as drawn

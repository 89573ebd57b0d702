"""Pictures of flow and depth, and image grids saved as PNG (numpy + OpenCV, no matplotlib).

All functions return or take RGB ``uint8`` images (H, W, 3); :func:`to_rgb8` converts float
images in [0, 1] (H, W, 3), (3, H, W) or grey (H, W).
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

__all__ = ["to_rgb8", "flow_to_rgb", "depth_to_rgb", "image_grid", "save_grid", "label", "zoom", "draw_seeds",
           "ContactSheet", "nice_ticks", "render_curves", "plot_curves"]


def to_rgb8(image) -> np.ndarray:
    """An image as RGB uint8 (H, W, 3).

    Accepts uint8 or float in [0, 1] (clipped), laid out (H, W, 3), (3, H, W), (H, W, 1), (1, H, W)
    or (H, W) (grey, repeated to three channels). Torch tensors are converted with ``.numpy()``.
    """
    a = np.asarray(image.detach().cpu().numpy() if hasattr(image, "detach") else image)
    if a.ndim == 3 and a.shape[0] in (1, 3) and a.shape[-1] not in (1, 3):
        a = np.moveaxis(a, 0, -1)
    if a.ndim == 3 and a.shape[-1] == 1:
        a = a[..., 0]
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=-1)
    if a.ndim != 3 or a.shape[-1] != 3:
        raise ValueError(f"image must be (H, W, 3), (3, H, W) or (H, W), got shape {a.shape}")
    if a.dtype == np.uint8:
        return np.ascontiguousarray(a)
    return np.ascontiguousarray((np.clip(np.nan_to_num(a.astype(np.float64)), 0, 1) * 255 + 0.5).astype(np.uint8))


def flow_to_rgb(flow, valid=None, max_magnitude: float | None = None) -> np.ndarray:
    """Colour-code a flow field: hue = direction, saturation = magnitude / max_magnitude.

    Zero flow is white; flow along +x (right) is red, +y (down) yellow-green, -x cyan, -y blue-violet
    (the HSV hue circle, angle = atan2(dy, dx)). Invalid pixels are black.

    Args:
        flow: (2, H, W) or (H, W, 2), channel 0 = x.
        valid: optional (H, W) or (1, H, W) mask; False / 0 pixels are drawn black.
        max_magnitude: the magnitude shown fully saturated; default the largest valid magnitude.

    Returns:
        RGB uint8 (H, W, 3).
    """
    f = np.asarray(flow.detach().cpu().numpy() if hasattr(flow, "detach") else flow, dtype=np.float64)
    if f.ndim == 3 and f.shape[0] != 2 and f.shape[-1] == 2:
        f = np.moveaxis(f, -1, 0)
    if f.ndim != 3 or f.shape[0] != 2:
        raise ValueError(f"flow must be (2, H, W) or (H, W, 2), got shape {f.shape}")
    H, W = f.shape[1:]
    ok = np.isfinite(f).all(0)
    if valid is not None:
        v = np.asarray(valid.detach().cpu().numpy() if hasattr(valid, "detach") else valid).reshape(H, W)
        ok &= v.astype(bool)
    f = np.where(ok, f, 0.0)
    mag = np.hypot(f[0], f[1])
    if max_magnitude is None:
        max_magnitude = float(mag[ok].max()) if ok.any() else 0.0
    sat = np.clip(mag / max_magnitude, 0, 1) if max_magnitude > 0 else np.zeros_like(mag)
    hue = (np.degrees(np.arctan2(f[1], f[0])) % 360.0) / 2.0  # OpenCV's 8-bit hue is 0..179
    hsv = np.stack([hue, sat * 255, np.full_like(hue, 255)], -1).round().astype(np.uint8)
    hsv[..., 0] %= 180
    rgb = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    rgb[~ok] = 0
    return rgb


def depth_to_rgb(depth, vmin: float | None = None, vmax: float | None = None, inverse: bool = True) -> np.ndarray:
    """Colour-map a depth map with OpenCV's TURBO map (near = red, far = blue); invalid is black.

    Args:
        depth: (H, W), (1, H, W) or (H, W, 1); values <= 0 or non-finite are invalid.
        vmin, vmax: the depth range mapped to the colour map; default the valid 2nd / 98th
            percentiles.
        inverse: map 1 / depth linearly (spreads the near range, like disparity pictures).

    Returns:
        RGB uint8 (H, W, 3).
    """
    d = np.asarray(depth.detach().cpu().numpy() if hasattr(depth, "detach") else depth, dtype=np.float64)
    if d.ndim == 3 and d.shape[0] == 1:
        d = d[0]
    elif d.ndim == 3 and d.shape[-1] == 1:
        d = d[..., 0]
    if d.ndim != 2:
        raise ValueError(f"depth must be (H, W), (1, H, W) or (H, W, 1), got shape {np.shape(depth)}")
    ok = np.isfinite(d) & (d > 0)
    if not ok.any():
        return np.zeros((*d.shape, 3), np.uint8)
    lo = float(np.percentile(d[ok], 2)) if vmin is None else vmin
    hi = float(np.percentile(d[ok], 98)) if vmax is None else vmax
    hi = max(hi, lo * (1 + 1e-6) + 1e-9)
    dc = np.clip(np.where(ok, d, hi), lo, hi)
    t = (1 / dc - 1 / hi) / (1 / lo - 1 / hi) if inverse else (hi - dc) / (hi - lo)
    bgr = cv2.applyColorMap((t * 255).round().astype(np.uint8), cv2.COLORMAP_TURBO)
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    rgb[~ok] = 0
    return rgb


def image_grid(rows, pad: int = 2, pad_value: int = 255) -> np.ndarray:
    """Tile rows of images into one RGB uint8 picture.

    Args:
        rows: a list of rows, each a list of images accepted by :func:`to_rgb8`. Every tile is
            resized (nearest neighbour) to the size of the first tile.
        pad: pixels between tiles and around the grid.
        pad_value: the grey level of the padding.

    Returns:
        RGB uint8 (rows * (h + pad) + pad, cols * (w + pad) + pad, 3); short rows are padded.
    """
    tiles = [[to_rgb8(im) for im in row] for row in rows]
    if not tiles or not any(tiles):
        raise ValueError("image_grid needs at least one image")
    h, w = next(t for row in tiles for t in row).shape[:2]
    cols = max(len(row) for row in tiles)
    out = np.full((len(tiles) * (h + pad) + pad, cols * (w + pad) + pad, 3), pad_value, np.uint8)
    for r, row in enumerate(tiles):
        for c, t in enumerate(row):
            if t.shape[:2] != (h, w):
                t = cv2.resize(t, (w, h), interpolation=cv2.INTER_NEAREST)
            y, x = pad + r * (h + pad), pad + c * (w + pad)
            out[y : y + h, x : x + w] = t
    return out


def save_grid(rows, path: str | Path, pad: int = 2) -> Path:
    """Write :func:`image_grid` of ``rows`` to ``path`` as PNG (folders are created)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    grid = image_grid(rows, pad=pad)
    if not cv2.imwrite(str(path), cv2.cvtColor(grid, cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write {path}")
    return path


# ----------------------------------------------------------------------------------------------
# labels, seed maps and line plots (added for scripts/figures.py)

FONT = cv2.FONT_HERSHEY_SIMPLEX
# Curve colours (RGB), given to the sorted curve labels in turn: blue, orange, green, red, purple, brown.
PALETTE = ((31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75))


def label(image, text: str, scale: float = 0.4) -> np.ndarray:
    """A copy of ``image`` (anything :func:`to_rgb8` takes) with ``text`` in white on a black box
    at the top-left corner."""
    out = to_rgb8(image).copy()
    (tw, th), base = cv2.getTextSize(text, FONT, scale, 1)
    cv2.rectangle(out, (0, 0), (tw + 4, th + base + 4), (0, 0, 0), cv2.FILLED)
    cv2.putText(out, text, (2, th + 2), FONT, scale, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def zoom(image, factor: int) -> np.ndarray:
    """``image`` as RGB uint8 enlarged ``factor`` times by pixel repetition (nearest neighbour)."""
    out = to_rgb8(image)
    return out if factor == 1 else np.repeat(np.repeat(out, factor, 0), factor, 1)


def draw_seeds(seeds, seed_mask, max_magnitude: float | None = None, radius: int = 1, background=None) -> np.ndarray:
    """Sparse seed flow in the colours of :func:`flow_to_rgb`, each seed drawn as a
    (2 radius + 1)^2 square so that single pixels are visible.

    Args:
        seeds: (2, H, W) or (H, W, 2) flow at the seed pixels (other values are ignored).
        seed_mask: (H, W) or (1, H, W); nonzero marks a seed.
        max_magnitude: the fully saturated magnitude; default the largest seed magnitude.
        radius: the half-width of a seed's square, in pixels.
        background: optional image (anything :func:`to_rgb8` takes) under the seeds; default black.

    Returns:
        RGB uint8 (H, W, 3). Where squares overlap, the later seed in row-major order wins.
    """
    mask = np.asarray(seed_mask.detach().cpu().numpy() if hasattr(seed_mask, "detach") else seed_mask)
    colours = flow_to_rgb(seeds, valid=mask, max_magnitude=max_magnitude)  # read at the seeds only
    H, W = colours.shape[:2]
    mask = mask.reshape(H, W) != 0
    out = np.zeros((H, W, 3), np.uint8) if background is None else to_rgb8(background).copy()
    ys, xs = np.nonzero(mask)
    for dy in range(-radius, radius + 1):
        for dx in range(-radius, radius + 1):
            y, x = np.clip(ys + dy, 0, H - 1), np.clip(xs + dx, 0, W - 1)
            out[y, x] = colours[ys, xs]
    return out


class ContactSheet:
    """Input | depth rows of up to ``rows`` evenly spaced frames of a stream of unknown length.

    Keeps a thumbnail pair of every ``step``-th frame added; when more than ``2 rows`` are kept it
    drops every other one and doubles ``step``, so memory stays bounded and the kept frames stay evenly
    spaced (the multiples of ``step``). :meth:`save` draws ``rows`` of them, first to last, each
    labelled with its name; depth is coloured per frame by :func:`depth_to_rgb`.

    Args:
        rows: rows of the sheet.
        width: width of a thumbnail in pixels (its height follows the frame's aspect ratio).
    """

    def __init__(self, rows: int = 6, width: int = 256):
        if rows < 1 or width < 1:
            raise ValueError(f"ContactSheet needs rows >= 1 and width >= 1, got rows={rows}, width={width}")
        self.rows, self.width = rows, width
        self._kept: list[tuple[str, np.ndarray, np.ndarray]] = []
        self._step = 1
        self.count = 0

    def add(self, name: str, image, depth) -> None:
        """Offer one frame: ``image`` as :func:`to_rgb8` takes it, ``depth`` (H, W) as :func:`depth_to_rgb`."""
        if self.count % self._step == 0:
            rgb = to_rgb8(image)
            size = (self.width, max(1, round(rgb.shape[0] * self.width / rgb.shape[1])))
            thumbs = [cv2.resize(a, size, interpolation=cv2.INTER_AREA) for a in (rgb, depth_to_rgb(depth))]
            self._kept.append((name, *thumbs))
            if len(self._kept) > 2 * self.rows:
                self._kept, self._step = self._kept[::2], 2 * self._step
        self.count += 1

    def _picked(self) -> list[tuple[str, np.ndarray, np.ndarray]]:
        n = len(self._kept)
        return [self._kept[i] for i in np.unique(np.linspace(0, n - 1, min(self.rows, n)).round().astype(int))]

    def names(self) -> list[str]:
        """The names of the frames :meth:`save` draws, top to bottom."""
        return [name for name, _, _ in self._picked()]

    def save(self, path: str | Path) -> Path:
        """Write the sheet as PNG (folders are created); ValueError when no frame was added."""
        if not self._kept:
            raise ValueError("ContactSheet.save: no frame was added")
        return save_grid([[label(rgb, name), d] for name, rgb, d in self._picked()], path)


def nice_ticks(lo: float, hi: float, n: int = 5, log: bool = False) -> tuple[float, float, np.ndarray]:
    """Axis limits and tick values covering [lo, hi].

    Linear: the step is the power of ten times 1, 2 or 5 nearest (hi - lo) / (n - 1); the limits
    are lo and hi rounded out to multiples of the step. Log (lo > 0): the limits are lo and hi
    padded by 5 % of the range in log10; the ticks are the values m * 10^k inside them, m in
    (1, 2, 5), or 1..9 where that gives fewer than four, or only 1 where it gives more than
    ``2 n``; linear ticks inside the limits where the range is too narrow for any of these.

    Returns:
        (axis_lo, axis_hi, ticks).
    """
    lo, hi = float(lo), float(hi)
    if log:
        if lo <= 0:
            raise ValueError(f"nice_ticks(log=True) needs lo > 0, got lo={lo}")
        a, b = np.log10(lo), np.log10(hi)
        pad = 0.05 * (b - a) if b > a else 0.1
        a, b = a - pad, b + pad

        def inside(mantissas):
            t = np.array([m * 10.0**k for k in range(int(np.floor(a)), int(np.ceil(b)) + 1) for m in mantissas])
            return t[(t >= 10**a) & (t <= 10**b)]

        ticks = inside((1, 2, 5))
        if len(ticks) < 4:
            ticks = inside(range(1, 10))
        elif len(ticks) > 2 * n:
            ticks = inside((1,))
        if len(ticks) < 2:  # less than a factor of two: linear ticks inside the limits
            t = nice_ticks(10**a, 10**b, n)[2]
            ticks = t[(t >= 10**a) & (t <= 10**b)]
        return float(10**a), float(10**b), ticks
    if hi <= lo:
        half = max(abs(lo) * 0.1, 0.5)
        lo, hi = lo - half, hi + half
    raw = (hi - lo) / max(n - 1, 1)
    e = np.floor(np.log10(raw))
    f = raw / 10**e
    step = (1 if f < 1.5 else 2 if f < 3 else 5 if f < 7 else 10) * 10**e
    a, b = np.floor(lo / step + 1e-9) * step, np.ceil(hi / step - 1e-9) * step
    ticks = np.round(np.arange(a, b + step / 2, step) / step) * step
    return float(a), float(b), ticks


def _tick_text(v: float, ticks: np.ndarray) -> str:
    if np.all(np.abs(ticks - np.round(ticks)) < 1e-9) and np.abs(ticks).max() < 1e6:
        return str(int(round(v)))
    return f"{v:.3g}"


# Panel layout of render_curves, in pixels: margins left, right, top (title + legend), bottom.
PLOT_MARGINS = (58, 14, 42, 34)


def render_curves(panels, panel_size: tuple[int, int] = (360, 240), cols: int = 3, log_y: bool = False,
                  x_label: str = "step") -> np.ndarray:
    """Line plots, one panel per entry, drawn with OpenCV: axes box, grid, ticks, tick labels,
    title, legend and one polyline per curve.

    Args:
        panels: a list of ``(title, {curve_label: (x, y)})``, x and y 1-D sequences of one length;
            non-finite points (and, with ``log_y``, non-positive ones) are dropped. A label has
            the same colour in every panel: :data:`PALETTE` in the sorted order of all labels.
        panel_size: (width, height) of one panel.
        cols: panels per row (fewer when there are fewer panels).
        log_y: logarithmic y axis.
        x_label: the x axis' caption.

    Returns:
        RGB uint8 (rows * height, cols * width, 3). In a panel, the data point (x, y) lands on
        pixel column ``L + (x - x_lo) / (x_hi - x_lo) * (width - L - R)`` and row
        ``height - B - (y - y_lo) / (y_hi - y_lo) * (height - T - B)`` (log10 of y and the limits
        with ``log_y``), with the margins (L, R, T, B) = :data:`PLOT_MARGINS` and the limits of
        :func:`nice_ticks`; the axes box runs along those limits.
    """
    if not panels:
        raise ValueError("render_curves needs at least one panel")
    labels = sorted({k for _, curves in panels for k in curves})
    colour = {k: PALETTE[i % len(PALETTE)] for i, k in enumerate(labels)}
    pw, ph = panel_size
    cols = min(cols, len(panels))
    rows = -(-len(panels) // cols)
    out = np.full((rows * ph, cols * pw, 3), 255, np.uint8)
    for i, (title, curves) in enumerate(panels):
        r, c = divmod(i, cols)
        out[r * ph : (r + 1) * ph, c * pw : (c + 1) * pw] = _panel(title, curves, colour, pw, ph, log_y, x_label)
    return out


def _panel(title, curves, colour, pw, ph, log_y, x_label) -> np.ndarray:
    img = np.full((ph, pw, 3), 255, np.uint8)
    L, R, T, B = PLOT_MARGINS
    x0, x1, y0, y1 = L, pw - R, T, ph - B
    cv2.putText(img, title, (6, 15), FONT, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
    data = {}
    for name, (x, y) in curves.items():
        x, y = np.asarray(x, np.float64).ravel(), np.asarray(y, np.float64).ravel()
        if x.shape != y.shape:
            raise ValueError(f"curve {name!r} of panel {title!r}: x has {x.size} points, y has {y.size}")
        keep = np.isfinite(x) & np.isfinite(y) & ((y > 0) if log_y else True)
        if keep.any():
            data[name] = (x[keep], np.log10(y[keep]) if log_y else y[keep])
    lx = 6  # legend: a short line and the label, left to right under the title
    for name in curves:
        cv2.line(img, (lx, 30), (lx + 16, 30), colour[name], 2, cv2.LINE_AA)
        cv2.putText(img, name, (lx + 20, 34), FONT, 0.38, (0, 0, 0), 1, cv2.LINE_AA)
        lx += 28 + cv2.getTextSize(name, FONT, 0.38, 1)[0][0]
    if not data:
        cv2.rectangle(img, (x0, y0), (x1, y1), (60, 60, 60), 1)
        cv2.putText(img, "no data", ((x0 + x1) // 2 - 28, (y0 + y1) // 2), FONT, 0.45, (120, 120, 120), 1, cv2.LINE_AA)
        return img
    xs = np.concatenate([d[0] for d in data.values()])
    ys = np.concatenate([d[1] for d in data.values()])
    xa, xb, xt = nice_ticks(xs.min(), xs.max())
    if log_y:
        ya, yb, yt = nice_ticks(10 ** ys.min(), 10 ** ys.max(), log=True)
        ya, yb, ypos = np.log10(ya), np.log10(yb), np.log10(yt)
    else:
        ya, yb, yt = nice_ticks(ys.min(), ys.max())
        ypos = yt
    px = lambda v: x0 + (np.asarray(v) - xa) / (xb - xa) * (x1 - x0)  # noqa: E731
    py = lambda v: y1 - (np.asarray(v) - ya) / (yb - ya) * (y1 - y0)  # noqa: E731
    for v, p in zip(xt, px(xt)):
        p = int(round(p))
        cv2.line(img, (p, y0), (p, y1), (225, 225, 225), 1)
        cv2.line(img, (p, y1), (p, y1 + 4), (60, 60, 60), 1)
        s = _tick_text(v, xt)
        w = cv2.getTextSize(s, FONT, 0.35, 1)[0][0]
        cv2.putText(img, s, (p - w // 2, y1 + 16), FONT, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
    for v, p in zip(yt, py(ypos)):
        p = int(round(p))
        cv2.line(img, (x0, p), (x1, p), (225, 225, 225), 1)
        cv2.line(img, (x0 - 4, p), (x0, p), (60, 60, 60), 1)
        s = _tick_text(v, yt)
        w = cv2.getTextSize(s, FONT, 0.35, 1)[0][0]
        cv2.putText(img, s, (x0 - 7 - w, p + 4), FONT, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
    w = cv2.getTextSize(x_label, FONT, 0.38, 1)[0][0]
    cv2.putText(img, x_label, ((x0 + x1 - w) // 2, ph - 5), FONT, 0.38, (0, 0, 0), 1, cv2.LINE_AA)
    for name, (x, y) in data.items():
        pts = np.stack([px(x), py(y)], -1)
        if len(pts) == 1:
            cv2.circle(img, tuple(int(round(v)) for v in pts[0]), 3, colour[name], cv2.FILLED, cv2.LINE_AA)
        else:
            # 3 fractional bits: sub-pixel vertices, so a line sits where its data says
            cv2.polylines(img, [np.round(pts * 8).astype(np.int32)], False, colour[name], 2, cv2.LINE_AA, shift=3)
    cv2.rectangle(img, (x0, y0), (x1, y1), (60, 60, 60), 1)
    return img


def plot_curves(panels, path: str | Path, **kwargs) -> Path:
    """Write :func:`render_curves` of ``panels`` (keyword arguments passed on) to ``path`` as PNG."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(render_curves(panels, **kwargs), cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write {path}")
    return path

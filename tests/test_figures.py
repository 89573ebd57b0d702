"""scripts/figures.py on tiny trained runs (grid sizes, the frames it shows, bad runs) and the
plotting helpers it adds to data.visualize (line plots on known data, seed squares, ticks)."""
import importlib.util
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

import train
from configs import load_config
from data import synthetic
from data.visualize import PALETTE, flow_to_rgb, draw_seeds, nice_ticks, plot_curves

ROOT = Path(__file__).resolve().parents[1]


def _figures():
    spec = importlib.util.spec_from_file_location("figures", ROOT / "scripts" / "figures.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _read(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert img is not None, f"{path} is not a readable image"
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


# ----------------------------------------------------------------------------------------------
# data.visualize helpers


def _pixels_of(img: np.ndarray, colour, tol: int = 30) -> np.ndarray:
    """(N, 2) (x, y) of the pixels within ``tol`` of ``colour`` in every channel."""
    ys, xs = np.nonzero((np.abs(img.astype(int) - np.array(colour)) <= tol).all(-1))
    return np.stack([xs, ys], -1)


def _axes_box(panel: np.ndarray) -> tuple[int, int, int, int]:
    """(x0, x1, y0, y1) of the dark-grey axes rectangle, found as the columns and rows that are
    mostly (60, 60, 60)."""
    box = (panel == 60).all(-1)
    cols = np.nonzero(box.sum(0) > 0.5 * panel.shape[0] * 0.5)[0]
    rows = np.nonzero(box.sum(1) > 0.5 * panel.shape[1] * 0.5)[0]
    return int(cols.min()), int(cols.max()), int(rows.min()), int(rows.max())


def test_plot_curves_lines_land_on_the_data(tmp_path):
    """y = x over [0, 10] runs corner to corner of the axes box (nice limits are exactly 0 and 10);
    y = 5 runs along its middle row; the second panel sits to the right; labels keep colours."""
    x = np.linspace(0, 10, 50)
    pw, ph = 300, 220
    path = plot_curves([("diag", {"a": (x, x), "b": (x, np.full_like(x, 5.0))}), ("other", {"b": ([0, 1], [1, 2])})],
                       tmp_path / "p.png", panel_size=(pw, ph), cols=2)
    img = _read(path)
    assert img.shape == (ph, 2 * pw, 3)
    left = img[:, :pw]
    x0, x1, y0, y1 = _axes_box(left)
    assert 20 < x0 < x1 < pw and 10 < y0 < y1 < ph
    a = _pixels_of(left, PALETTE[0])  # "a" is first in sorted order
    a = a[(a[:, 1] > y0 + 2) & (a[:, 1] < y1 - 2) & (a[:, 0] > x0 + 2)]  # the line, not the legend
    assert len(a) > 0.8 * (x1 - x0)
    # distance of every line pixel to the segment (x0, y1) -> (x1, y0)
    d = np.abs((y0 - y1) * (a[:, 0] - x0) - (x1 - x0) * (a[:, 1] - y1)) / math.hypot(x1 - x0, y1 - y0)
    assert d.max() <= 2.0
    assert a[:, 0].min() <= x0 + 4 and a[:, 0].max() >= x1 - 4
    b = _pixels_of(left, PALETTE[1])
    b = b[(b[:, 1] > y0 + 2) & (b[:, 0] > x0 + 2)]
    assert len(b) > 0.8 * (x1 - x0)
    assert np.abs(b[:, 1] - (y0 + y1) / 2).max() <= 1.5
    assert len(_pixels_of(img[:, pw:], PALETTE[1])) > 50 and len(_pixels_of(img[:, pw:], PALETTE[0])) == 0


def test_plot_curves_log_axis(tmp_path):
    """On a log axis, y = 10^x is a straight line from corner to corner of the box."""
    x = np.linspace(0, 2, 40)
    img = _read(plot_curves([("log", {"c": (x, 10**x)})], tmp_path / "l.png", panel_size=(300, 220), log_y=True))
    x0, x1, y0, y1 = _axes_box(img)
    # nice_ticks(log) pads the decades by 5 % of the range: the data spans the inner 1/1.1 of the box
    lo, hi, _ = nice_ticks(1, 100, log=True)
    assert math.isclose(math.log10(hi) - math.log10(lo), 2.2)
    c = _pixels_of(img, PALETTE[0])
    c = c[(c[:, 1] > y0 + 2) & (c[:, 1] < y1 - 2) & (c[:, 0] > x0 + 2)]
    iy0, iy1 = y0 + (y1 - y0) * 0.1 / 2.2, y1 - (y1 - y0) * 0.1 / 2.2
    d = np.abs((iy0 - iy1) * (c[:, 0] - x0) - (x1 - x0) * (c[:, 1] - iy1)) / math.hypot(x1 - x0, iy1 - iy0)
    assert len(c) > 0.8 * (x1 - x0) and d.max() <= 2.0


def test_plot_curves_rejects_bad_input(tmp_path):
    with pytest.raises(ValueError, match="at least one panel"):
        plot_curves([], tmp_path / "x.png")
    with pytest.raises(ValueError, match="curve 'a' of panel 't'"):
        plot_curves([("t", {"a": ([0, 1, 2], [1, 2])})], tmp_path / "x.png")


@pytest.mark.parametrize("lo,hi", [(0, 10), (0.163, 0.74), (3, 3), (-7.5, 1234.0), (2, 6)])
def test_nice_ticks_linear(lo, hi):
    a, b, t = nice_ticks(lo, hi)
    step = t[1] - t[0]
    mant = step / 10 ** math.floor(math.log10(step))
    assert a <= lo and b >= hi and math.isclose(t[0], a) and math.isclose(t[-1], b)
    assert np.allclose(np.diff(t), step) and any(math.isclose(mant, m) for m in (1, 2, 5))
    assert 3 <= len(t) <= 11


def test_nice_ticks_log():
    a, b, t = nice_ticks(0.001, 100, log=True)
    assert np.allclose(t, 10.0 ** np.arange(-3, 3)) and a < 0.001 and b > 100
    a, b, t = nice_ticks(0.16, 0.74, log=True)
    assert np.allclose(t, [0.2, 0.3, 0.4, 0.5, 0.6, 0.7])
    a, b, t = nice_ticks(0.170, 0.175, log=True)  # too narrow for m * 10^k: linear ticks inside
    assert len(t) >= 2 and (t >= a).all() and (t <= b).all()
    with pytest.raises(ValueError, match="lo > 0"):
        nice_ticks(0, 1, log=True)


def test_draw_seeds_squares():
    """Each seed becomes a 3x3 square of its flow colour (clipped at the border), else background."""
    H, W = 9, 12
    seeds = np.zeros((2, H, W))
    mask = np.zeros((H, W))
    seeds[:, 4, 5], mask[4, 5] = (3.0, 0.0), 1  # +x at full scale: red
    seeds[:, 0, 0], mask[0, 0] = (0.0, 0.0), 1  # zero flow: white
    out = draw_seeds(seeds, mask, max_magnitude=3.0)
    want = np.zeros((H, W, 3), np.uint8)
    want[3:6, 4:7] = (255, 0, 0)
    want[0:2, 0:2] = (255, 255, 255)
    np.testing.assert_array_equal(out, want)
    # the colours are flow_to_rgb's, and a background shows through between the seeds
    bg = np.full((H, W, 3), 40, np.uint8)
    out = draw_seeds(seeds, mask[None], max_magnitude=6.0, radius=0, background=bg)
    assert (out[4, 5] == flow_to_rgb(seeds, max_magnitude=6.0)[4, 5]).all()
    assert (out[mask == 0] == 40).all()


# ----------------------------------------------------------------------------------------------
# the script on tiny runs


@pytest.fixture(scope="module")
def tiny_runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("figures")
    data = synthetic.generate("tiny", 0, base / "set", progress=False)

    def run(name, *ablation):
        extra = [x for a in ablation for x in ("--config", a)]
        argv = ["--config", "configs/tiny.yaml", *extra, "--out", str(base / name), "--set", f"data.root={data}",
                "--set", f"data.cache_dir={base / 'cache'}", "--no-eval"]
        assert train.main(argv) == 0
        return base / name

    return {"baseline": run("baseline", "configs/ablation/1_rgb_rposenet_nofilter.yaml"),
            "ours": run("ours"),
            "noprop": run("noprop", "configs/ablation/3_noprop_fposenet_nofilter.yaml"),
            "data": data, "tmp": base}


def _grid_shape(rows, cols, h, w, pad=2):
    return rows * (h + pad) + pad, cols * (w + pad) + pad, 3


def synthetic_rgb8(image_chw) -> np.ndarray:
    """A (3, H, W) float image in [0, 1] as RGB uint8 (H, W, 3), rounded to nearest."""
    return (np.clip(image_chw.numpy().transpose(1, 2, 0), 0, 1) * 255 + 0.5).astype(np.uint8)


def test_figures_on_tiny_runs(tiny_runs, tmp_path):
    fig = _figures()
    cfg = load_config(tiny_runs["ours"] / "config.yaml")
    h, w = cfg.data.height, cfg.data.width
    out = tmp_path / "all"
    assert fig.main(["--baseline", str(tiny_runs["baseline"]), "--ours", str(tiny_runs["ours"]), "--noprop",
                     str(tiny_runs["noprop"]), "--runs", str(tiny_runs["ours"]), "--out", str(out), "--frames", "3",
                     "--device", "cpu"]) == 0
    z = math.ceil(256 / w)  # the automatic zoom
    depth, flow, losses = (_read(out / f"{n}.png") for n in ("depth_compare", "flow_compare", "losses"))
    assert depth.shape == _grid_shape(3, 4, h * z, w * z)
    assert flow.shape == _grid_shape(3, 5, h * z, w * z)
    assert losses.shape == (240, 3 * 360, 3)  # baseline, ours, noprop: --runs repeats ours

    # the first row shows the first validation frame (below its label), enlarged z times
    val = train.build_dataset(cfg, tiny_runs["data"], "val")
    rgb = np.repeat(np.repeat(synthetic_rgb8(val[0]["image_tgt"]), z, 0), z, 1)
    for grid in (depth, flow):
        np.testing.assert_array_equal(grid[2 + 24 : 2 + h * z, 2 : 2 + w * z], rgb[24:])
    # the last row shows the last validation frame
    rgb = np.repeat(np.repeat(synthetic_rgb8(val[len(val) - 1]["image_tgt"]), z, 0), z, 1)
    y = 2 + 2 * (h * z + 2)
    np.testing.assert_array_equal(depth[y + 24 : y + h * z, 2 : 2 + w * z], rgb[24:])
    # the baseline's losses panel (stage 3 only) holds its curve's colour, the ours panel both stages
    assert len(_pixels_of(losses[:, 360:720], PALETTE[0])) > 50 and len(_pixels_of(losses[:, 360:720], PALETTE[1])) > 50
    assert len(_pixels_of(losses[:, :360], PALETTE[1])) > 50 and len(_pixels_of(losses[:, :360], PALETTE[0])) == 0

    # without --noprop the flow figure drops that column; an explicit zoom sets the tile size
    out = tmp_path / "noprop_less"
    assert fig.main(["--baseline", str(tiny_runs["baseline"]), "--ours", str(tiny_runs["ours"]), "--out", str(out),
                     "--frames", "2", "--zoom", "3", "--device", "auto"]) == 0
    assert _read(out / "flow_compare.png").shape == _grid_shape(2, 4, h * 3, w * 3)
    assert _read(out / "depth_compare.png").shape == _grid_shape(2, 4, h * 3, w * 3)
    assert _read(out / "losses.png").shape == (240, 2 * 360, 3)


def test_figures_refuse_bad_runs(tiny_runs, tmp_path):
    fig = _figures()
    with pytest.raises(SystemExit, match="no stage1.pt"):  # the photometric baseline has no SF-Net
        fig.main(["--baseline", str(tiny_runs["ours"]), "--ours", str(tiny_runs["baseline"]), "--out", str(tmp_path)])
    with pytest.raises(SystemExit, match="not a trained run folder"):
        fig.main(["--baseline", str(tmp_path), "--ours", str(tiny_runs["ours"]), "--out", str(tmp_path)])
    with pytest.raises(SystemExit):
        fig.main(["--baseline", str(tiny_runs["baseline"]), "--ours", str(tiny_runs["ours"]), "--out", str(tmp_path),
                  "--frames", "0"])

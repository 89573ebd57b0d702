"""Turn bench_all results (JSON) into the markdown tables of BENCHMARKS.md.

One line per op, size and mode: the best time of each kind of implementation, the speed-up of the
fastest Warp variant over each kind of PyTorch variant, and the memory floor's share of the
fastest Warp time. Kinds: ``warp`` (eager), ``warp+graph`` (the best captured Warp variant),
``torch`` (the fastest eager PyTorch version: for bilinear_warp the faster of grid_sample and the
explicit-gather reference), ``torch+graph`` and ``torch.compile``. Then the training step, then
what failed, what was not run by design (``not_run``: say, the CUDA-graph capture of a reference
that synchronises with the host) and what was skipped for time.

    PYTHONPATH=. python bench/summarize.py bench/results/<card>_<date>.json [more.json ...]
    PYTHONPATH=. python bench/summarize.py --modes "fwd+bwd,fwd+bwd(flow)" FILE   # those modes only
    PYTHONPATH=. python bench/summarize.py --targets FILE            # against the speed targets
    PYTHONPATH=. python bench/summarize.py --headline FILE [FILE ...]  # one column per card

Several files (say, a run split by --sizes) are merged; their cards must match. With
``--headline`` each file is one card.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

from cli import ArgumentParser, UserError, entry_point

KINDS = ("warp", "warp+graph", "torch", "torch+graph", "torch.compile")
SPEEDUP_OVER = {"x_torch": "torch", "x_graph": "torch+graph", "x_compile": "torch.compile"}
SUMMARY_COLUMNS = ["op", "size", "mode", *KINDS, *SPEEDUP_OVER, "floor_ms", "floor_share"]
TRAIN_COLUMNS = [
    "impl", "size", "median_ms", "host_ms", "examples_per_s", "seg_teacher_ms", "seg_nets_ms", "seg_loss_ms",
    "seg_backward_ms", "seg_optimizer_ms", "ops_ms", "ops_share", "speedup_vs_torch", "peak_mib",
]  # fmt: skip


def impl_kind(impl: str) -> str:
    """The kind of an implementation name of the per-op benchmarks (see the module docstring)."""
    side = "warp" if impl.startswith("warp") else "torch"
    if "graph" in impl:
        return f"{side}+graph"
    if "compile" in impl:
        return "torch.compile"
    return side


def _size(r: dict) -> str:
    return f"{r['B']}x{r['H']}x{r['W']}"


def summary_rows(rows: list[dict]) -> list[dict]:
    """One dict per (op, size, mode) of the per-op rows, with the columns of ``SUMMARY_COLUMNS``."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        if r.get("op") in (None, "train_step") or "B" not in r or r.get("mode") == "-":  # "-": a whole op failed
            continue
        groups.setdefault((r["op"], _size(r), r["mode"]), []).append(r)
    out = []
    for (op, size, mode), members in groups.items():
        s = {"op": op, "size": size, "mode": mode}
        for r in members:
            t = r.get("median_ms")
            k = impl_kind(r["impl"])
            if t and (s.get(k) is None or t < s[k]):
                s[k] = t
        warp = [s[k] for k in ("warp", "warp+graph") if s.get(k)]
        best_warp = min(warp) if warp else None
        for col, kind in SPEEDUP_OVER.items():
            if best_warp and s.get(kind):
                s[col] = s[kind] / best_warp
        floor = next((r["floor_ms"] for r in members if r.get("floor_ms") is not None), None)
        if floor is not None:
            s["floor_ms"] = floor
            if best_warp:
                s["floor_share"] = floor / best_warp
        out.append(s)
    return out


def train_rows(rows: list[dict]) -> list[dict]:
    return [dict(r, size=_size(r)) if "B" in r else dict(r) for r in rows if r.get("op") == "train_step"]


def failures(rows: list[dict]) -> list[str]:
    return [
        f"{r.get('op')} {_size(r) if 'B' in r else r.get('size', '')} {r.get('impl')} {r.get('mode')}: {r['error']}"
        for r in rows
        if r.get("error")
    ]


def not_run(rows: list[dict]) -> list[str]:
    """The variants left out by design, one line per op, implementation and reason (modes and sizes merged)."""
    groups: dict[tuple, dict[str, list]] = {}
    for r in rows:
        if r.get("not_run"):
            g = groups.setdefault((r.get("op"), r.get("impl"), r["not_run"]), {"modes": [], "sizes": []})
            for key, value in (("modes", r.get("mode")), ("sizes", _size(r) if "B" in r else None)):
                if value and value not in g[key]:
                    g[key].append(value)
    return [
        f"{op} {impl} {'/'.join(g['modes'])}" + (f" at {', '.join(g['sizes'])}" if g["sizes"] else "") + f": {why}"
        for (op, impl, why), g in groups.items()
    ]


def _cell(v, column: str = "") -> str:
    """Three significant digits; shares as percentages."""
    if v is None:
        return "–"
    if isinstance(v, float):
        if not math.isfinite(v):
            return str(v)
        if column.endswith("share"):
            return f"{100 * v:.2g} %"
        return f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}"
    return str(v)


def markdown_table(rows: list[dict], columns: list[str], headers: dict | None = None) -> str:
    headers = headers or {}
    lines = ["| " + " | ".join(headers.get(c, c) for c in columns) + " |", "|" + " --- |" * len(columns)]
    lines += ["| " + " | ".join(_cell(r.get(c), c) for c in columns) + " |" for r in rows]
    return "\n".join(lines)


SUMMARY_HEADERS = {
    "warp": "warp ms", "warp+graph": "warp+graph ms", "torch": "torch ms", "torch+graph": "torch+graph ms",
    "torch.compile": "torch.compile ms", "x_torch": "× torch", "x_graph": "× torch+graph",
    "x_compile": "× compile", "floor_ms": "floor ms", "floor_share": "floor share",
}  # fmt: skip


TEXT_COLUMNS = ["op", "mode", *KINDS, *SPEEDUP_OVER, "floor_share"]
TEXT_HEADERS = {"torch.compile": "compile", "floor_share": "floor%"}


def text_table(summary: list[dict]) -> str:
    """``summary_rows`` as compact plain text, one section per size (a console's last lines are few)."""

    def fmt(v, col):
        if v is None:
            return "-"
        if isinstance(v, float):
            return f"{100 * v:.2g}" if col == "floor_share" else f"{v:.3g}"
        return str(v)

    header = [TEXT_HEADERS.get(c, c) for c in TEXT_COLUMNS]
    cells = {}
    for r in summary:
        cells.setdefault(r["size"], []).append([fmt(r.get(c), c) for c in TEXT_COLUMNS])
    every = [header] + [row for rows in cells.values() for row in rows]
    widths = [max(len(row[i]) for row in every) for i in range(len(header))]

    def line(row):
        return " ".join(v.ljust(w) for v, w in zip(row, widths)).rstrip()

    out = [line(header)]
    for size, rows in cells.items():
        out.append(f"-- {size}")
        out += [line(row) for row in rows]
    return "\n".join(out)


def read_record(path: str | Path) -> dict:
    """One ``bench_all.py`` result file."""
    try:
        record = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise UserError(f"{path} does not exist") from None
    except (OSError, ValueError) as e:  # unreadable, or not JSON
        raise UserError(f"{path} cannot be read as JSON ({e})") from None
    if not (isinstance(record, dict) and {"environment", "results"} <= set(record)):
        raise UserError(f"{path} is not a bench_all.py result (no 'environment' and 'results'); "
                        "give a bench/results/<card>_<date>.json")
    return record


def load(paths: list[str | Path]) -> dict:
    """The records of ``paths`` merged: the first one's environment, everyone's rows."""
    records = [read_record(p) for p in paths]
    cards = {r["environment"].get("card") for r in records}
    if len(cards) > 1:
        raise UserError(f"the files come from different cards {sorted(cards)}; summarize each card on its own")
    merged = dict(records[0])
    # A variant measured in several files (a re-run) counts once: the last file's figure.
    latest = {}
    for row in (row for r in records for row in r["results"]):
        latest[tuple(row.get(k) for k in ("op", "part", "B", "H", "W", "impl", "mode"))] = row
    merged["results"] = list(latest.values())
    done = {(row.get("part"), f"{row['B']}x{row['H']}x{row['W']}") for row in merged["results"] if "B" in row}
    done |= {(row.get("part"), "config") for row in merged["results"] if row.get("op") == "train_step"}
    merged["skipped"] = [s for r in records for s in r.get("skipped", []) if (s["part"], s["size"]) not in done]
    merged["copy_bandwidth"] = [r.get("copy_bandwidth") for r in records]
    return merged


def markdown(record: dict, modes: list[str] | None = None) -> str:
    """The card, the per-op table (of ``modes``, default all), the training step, what failed or
    was left out."""
    env = record["environment"]
    bws = [b["gb_per_s"] for b in record.get("copy_bandwidth", []) if b]
    parts = [
        f"Card: **{env.get('card')}** ({env.get('card_memory_gib', '?')} GiB), driver {env.get('driver')}"
        + (f" (CUDA driver API {env['cuda_driver_api']})" if env.get("cuda_driver_api") else "")
        + f", CUDA runtime {env.get('cuda_runtime')}, torch {env.get('torch')}, warp {env.get('warp')}, "
        f"{env.get('date')}. Copy bandwidth (read + write): "
        + (", ".join(f"{b:.0f} GB/s" for b in bws) or "not measured")
        + ". Times are medians in ms (CUDA events); × columns are speed-ups of the fastest Warp variant; "
        "floor share = floor / fastest Warp time.",
        markdown_table([r for r in summary_rows(record["results"]) if not modes or r["mode"] in modes],
                       SUMMARY_COLUMNS, SUMMARY_HEADERS),
    ]
    train = train_rows(record["results"])
    if train:
        parts += ["Training step (stage 3, `configs/full.yaml`), ops: warp vs torch:",
                  markdown_table(train, TRAIN_COLUMNS)]
    fails = failures(record["results"])
    if fails:
        parts.append("Failed variants:\n\n" + "\n".join(f"- {f}" for f in fails))
    left_out = not_run(record["results"])
    if left_out:
        parts.append("Not run (by design):\n\n" + "\n".join(f"- {f}" for f in left_out))
    if record.get("skipped"):
        parts.append("Skipped (time budget): " + ", ".join(f"{s['part']} {s['size']}" for s in record["skipped"]))
    return "\n\n".join(parts)


# ----------------------------------------------------------------------------------------------
# the speed targets: forward + backward, at 8x192x256 and 4x480x640, on one H100 or H200

TARGET_SIZES = ("8x192x256", "4x480x640")
TARGET_X_EAGER = 10.0  # over eager PyTorch
TARGET_X_BEST = 2.0  # over the better of CUDA-graph replay and torch.compile
TARGET_FLOOR_SHARE = 0.5  # at 4x480x640
TARGET_TRAIN_STEP = 1.5  # ops: warp over ops: torch, eager and graph-replayed


def fwd_bwd(summary: list[dict], size: str) -> dict[str, dict]:
    """The fwd+bwd summary row of each op at ``size``, and the warp's flow-only one, by label."""
    label = {"fwd+bwd": "{op}", "fwd+bwd(flow)": "{op}, flow gradient only"}
    return {label[r["mode"]].format(op=r["op"]): r for r in summary if r["size"] == size and r["mode"] in label}


def best_warp(s: dict) -> float | None:
    return min((s[k] for k in ("warp", "warp+graph") if s.get(k)), default=None)


def best_torch(s: dict) -> float | None:
    """The better of CUDA-graph replay and torch.compile of the PyTorch reference."""
    return min((s[k] for k in ("torch+graph", "torch.compile") if s.get(k)), default=None)


def train_step(record: dict) -> dict[str, dict]:
    """The training-step rows by implementation (warp, torch, warp+graph, torch+graph)."""
    return {r["impl"]: r for r in train_rows(record["results"]) if r.get("median_ms")}


def _versus(warp: float | None, torch: float | None) -> str:
    return f"{_cell(warp)} vs {_cell(torch)} ms ({_cell(torch / warp)}×)" if warp and torch else "–"


def headline(records: list[dict], size: str = TARGET_SIZES[0]) -> str:
    """fwd+bwd at ``size``, one column per card: the fastest Warp time vs the better of PyTorch's
    graph replay and torch.compile, and the speed-up; then the training step, eager and graph-replayed."""
    per_card = [fwd_bwd(summary_rows(r["results"]), size) for r in records]
    steps = [train_step(r) for r in records]
    cards = " | ".join(r["environment"]["card"] for r in records)
    lines = [f"| fwd+bwd, {size}: Warp vs best PyTorch | {cards} |", "|" + " --- |" * (len(records) + 1)]
    for label in per_card[0]:
        cells = [_versus(best_warp(c[label]), best_torch(c[label])) if label in c else "–" for c in per_card]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    for what, warp, torch in (("eager", "warp", "torch"), ("CUDA graph", "warp+graph", "torch+graph")):
        cells = [_versus(st.get(warp, {}).get("median_ms"), st.get(torch, {}).get("median_ms")) for st in steps]
        lines.append(f"| training step, {what} (ops: warp vs torch) | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def targets(record: dict) -> str:
    """Per op, fwd+bwd: × eager / × best (fastest Warp ms) at both target sizes and the floor share at
    the larger, a missed target in bold; then the training step's speed-ups."""

    def mark(v, target, text=None):
        text = text or _cell(v)
        return text if v is not None and v >= target else f"**{text}**"

    def speedups(s):
        w, t = (best_warp(s), best_torch(s)) if s else (None, None)
        return f"{mark(s['x_torch'], TARGET_X_EAGER)} / {mark(t / w, TARGET_X_BEST)} ({_cell(w)})" if w and t else "–"

    small, large = (fwd_bwd(summary_rows(record["results"]), size) for size in TARGET_SIZES)
    head = [f"{size}: × eager / × best (ms)" for size in TARGET_SIZES] + [f"floor share {TARGET_SIZES[1]}"]
    lines = ["| op | " + " | ".join(head) + " |", "|" + " --- |" * 4]
    for label in small:
        share = large.get(label, {}).get("floor_share")
        cells = [speedups(small[label]), speedups(large.get(label)),
                 mark(share, TARGET_FLOOR_SHARE, _cell(share, "floor_share"))]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    st = train_step(record)
    ratio = {what: st[t]["median_ms"] / st[w]["median_ms"] for what, w, t in
             (("eager", "warp", "torch"), ("graph-replayed", "warp+graph", "torch+graph")) if w in st and t in st}
    if ratio:
        size = _size(st["warp"]) if "warp" in st else "?"
        speeds = ", ".join(f"{k} {mark(v, TARGET_TRAIN_STEP)}×" for k, v in ratio.items())
        lines.append(f"| training step ({size}) | {speeds} | | |")
    return "\n".join(lines)


@entry_point
def main(argv=None):
    p = ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("paths", nargs="+", help="bench_all JSON files")
    p.add_argument("--modes", default=None, help="comma-separated modes of the per-op table (default all)")
    what = p.add_mutually_exclusive_group()
    what.add_argument("--targets", action="store_true", help="the table against the speed targets")
    what.add_argument("--headline", action="store_true", help="fwd+bwd at 8x192x256, one column per file (card)")
    args = p.parse_args(argv)
    if args.headline:
        text = headline([read_record(path) for path in args.paths])
    elif args.targets:
        text = targets(load(args.paths))
    else:
        text = markdown(load(args.paths), args.modes.split(",") if args.modes else None)
    print(text)
    return text


if __name__ == "__main__":
    main()

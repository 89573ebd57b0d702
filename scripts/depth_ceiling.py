"""The depth a DepthNet configuration can learn at all: the same net, steps, batch and optimiser as
stage 3, supervised by the true depth (scale-invariant L1 on log depth at the loss scales) instead of
a teacher, scored on the validation split like a run. No unsupervised run of that configuration can
beat it; a fixed layout template (the training depths' mean normalised log depth per pixel) and a
constant depth are printed beside it.

    python scripts/depth_ceiling.py --variants FILE [--seeds 0 1 2 3] [--parallel 4] [--out DIR]

Variants file: one per line, ``NAME ARGS...`` with train.py's ``--config`` / ``--set`` arguments.
"""
from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def _args(tokens: list[str]) -> tuple[list[str], list[str]]:
    configs, sets, it = [], [], iter(tokens)
    for t in it:
        if t == "--config":
            configs.append(next(it))
        elif t == "--set":
            sets.append(next(it))
        else:
            raise SystemExit(f"error: variant argument {t!r}: only --config and --set are allowed")
    return configs, sets


def one(name: str, tokens: list[str], seed: int) -> dict:
    import numpy as np
    import torch

    import train as T
    from configs import load_config
    from eval import depth_metrics, mean_metrics
    from models.augment import color_jitter, flip_batch

    configs, sets = _args(tokens)
    cfg = load_config(configs, [*sets, f"seed={seed}"])
    rt = T.Runtime(cfg.device, single=True)
    root = T.dataset_root(cfg, rt)
    tr, va = T.build_dataset(cfg, root, "train"), T.build_dataset(cfg, root, "val")
    X = torch.stack([tr[i]["image_tgt"] for i in range(len(tr))]).to(rt.device)
    D = torch.stack([tr[i]["depth_tgt"] for i in range(len(tr))]).to(rt.device)
    K = torch.stack([tr[i]["K"] for i in range(len(tr))]).to(rt.device)
    torch.manual_seed(cfg.seed + 3)
    net, _ = T.build_depth_pose(cfg)
    net = net.to(rt.device).train()
    stage = T.Stage("ceiling", {"depth": net}, cfg.stage3, Path("/nonexistent"), cfg, rt,
                    warmup={"depth": cfg.stage3.depth_warmup})
    g = torch.Generator().manual_seed(cfg.seed)
    t0 = time.time()
    for _ in range(cfg.stage3.steps):
        idx = torch.randint(0, len(X), (cfg.data.batch_size,), generator=g).to(rt.device)
        batch = {"image_tgt": X[idx], "images_src": X[idx][:, None], "depth_tgt": D[idx], "K": K[idx]}
        if cfg.augment.flip:
            batch, _, _ = flip_batch(batch, None, None)
        d = batch["depth_tgt"].clamp(min=cfg.eval.min_depth)
        valid = batch["depth_tgt"] > 0
        loss = 0.0
        for pred in T.full_res_depths(net(color_jitter(batch["image_tgt"], cfg.augment.color)), d.shape[-2:]):
            r = (torch.log(pred) - torch.log(d)) * valid
            r = r - r.sum(dim=(1, 2, 3), keepdim=True) / valid.sum(dim=(1, 2, 3), keepdim=True).clamp(min=1)
            loss = loss + (r.abs() * valid).sum() / valid.sum().clamp(min=1)
        stage.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.stage3.grad_clip)
        stage.optimizer.step()
        stage.step += 1
        stage.set_lr()
        if stage.ema is not None:  # stage3.ema: the result is the weights' average, as in a run
            stage._update_ema()
    if stage.ema is not None:
        net.load_state_dict(stage.ema["depth"])
    net.eval()
    e = cfg.eval
    rows = []
    with torch.no_grad():
        for i in range(len(va)):
            item = va[i]
            pred = T.full_res_depths(net(item["image_tgt"][None].to(rt.device)), item["depth_tgt"].shape[-2:])[0]
            rows.append(depth_metrics(pred[0, 0], item["depth_tgt"][0], e.min_depth, e.max_depth, e.crop, True))
    m = mean_metrics(rows)
    return {"name": name, "seed": seed, "abs_rel": m["abs_rel"], "d1": m["d1"], "seconds": time.time() - t0,
            "args": tokens}


def references(tokens: list[str]) -> dict:
    """AbsRel / d1 of a constant depth and of the training set's fixed layout template."""
    import numpy as np
    import torch

    import train as T
    from configs import load_config
    from eval import depth_metrics, mean_metrics

    configs, sets = _args(tokens)
    cfg = load_config(configs, sets)
    rt = T.Runtime("cpu", single=True)
    root = T.dataset_root(cfg, rt)
    tr, va = T.build_dataset(cfg, root, "train"), T.build_dataset(cfg, root, "val")
    logs = []
    for i in range(len(tr)):
        d = tr[i]["depth_tgt"][0].double()
        logs.append(torch.log(d.clamp(min=1e-3) / d[d > 0].median()))
    template = torch.exp(torch.stack(logs).mean(0))
    e = cfg.eval
    out = {}
    for name, pred in (("constant", lambda gt: torch.ones_like(gt)), ("template", lambda gt: template)):
        m = mean_metrics([depth_metrics(pred(va[i]["depth_tgt"][0]), va[i]["depth_tgt"][0], e.min_depth, e.max_depth,
                                        e.crop, True) for i in range(len(va))])
        out[name] = {"abs_rel": m["abs_rel"], "d1": m["d1"]}
    return out


def main(argv=None) -> int:
    import numpy as np

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--variants", type=Path, required=True)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3])
    ap.add_argument("--parallel", type=int, default=2)
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args(argv)
    variants = []
    for line in a.variants.read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            name, *tokens = shlex.split(line)
            variants.append((name, tokens))
    refs = {}
    for name, tokens in variants:  # one reference per data set (the --config / data.* arguments)
        key = " ".join(t for t in tokens if t.endswith(".yaml") or t.startswith("data."))
        if key not in refs:
            refs[key] = references(tokens)
    import multiprocessing as mp

    with ProcessPoolExecutor(a.parallel, mp_context=mp.get_context("spawn")) as pool:
        futs = [pool.submit(one, n, t, s) for n, t in variants for s in a.seeds]
        results = []
        for f in futs:
            r = f.result()
            results.append(r)
            print(f"{r['name']} seed {r['seed']}: AbsRel {r['abs_rel']:.3f} d1 {r['d1']:.3f} ({r['seconds']:.0f} s)", flush=True)
            write(a.out, variants, results, refs)
    print(write(a.out, variants, results, refs))
    return 0


def write(out: Path | None, variants, results: list[dict], refs: dict) -> str:
    """The table of the results so far (written to ``out`` after every run: a call cut off by its
    time limit still brings back what finished)."""
    import numpy as np

    lines = ["| variant | AbsRel mean ± std (seeds) | d1 mean | constant | template |", "|---|---|---|---|---|"]
    for name, tokens in variants:
        rs = [r for r in results if r["name"] == name]
        if not rs:
            continue
        ab = np.array([r["abs_rel"] for r in rs])
        key = " ".join(t for t in tokens if t.endswith(".yaml") or t.startswith("data."))
        c, t = refs[key]["constant"], refs[key]["template"]
        lines.append(f"| {name} | {ab.mean():.3f} ± {ab.std():.3f} ({', '.join(f'{x:.3f}' for x in ab)}) | "
                     f"{np.mean([r['d1'] for r in rs]):.3f} | {c['abs_rel']:.3f} | {t['abs_rel']:.3f} |")
    text = "\n".join(lines)
    if out:
        out.mkdir(parents=True, exist_ok=True)
        (out / "depth_ceiling.json").write_text(json.dumps({"results": results, "references": refs}, indent=1))
        (out / "depth_ceiling.md").write_text(text + "\n")
    return text


if __name__ == "__main__":
    sys.exit(main())

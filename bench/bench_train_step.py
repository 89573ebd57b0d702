"""Benchmark of one stage-3 training step (SF-Net teacher, DepthNet, PoseNet, all losses): ops warp vs torch.

The step is train.py's ``stage3_depth_pose`` step followed by what ``Stage.train`` does with its
loss (zero_grad, backward, gradient clipping, Adam, the LR scheduler), on synthetic batches of the
training shape (configs/full.yaml: B = 8, 192 x 256, two source views, 16 CSPN steps): images in
[0, 1], NYU-like intrinsics (f = 0.81 W), about 0.5 % of the pixels seeded. Both op sets run in
this process on identically initialised models, each on its own copy.

Per op set it reports

* ``median_ms``: the whole step (CUDA events around it, median over the repetitions, batches
  rotated), ``host_ms`` the host time to issue it (when ``host_ms`` reaches ``median_ms`` the GPU
  waits on launches), ``examples_per_s``;
* ``seg_*_ms``: the step's stages, from CUDA events between them: teacher (SF-Net forward with
  CSPN, no grad), nets (DepthNet + PoseNet forward), loss (``depth_pose_loss`` forward), backward,
  optimizer;
* ``cspn_ms``: the teacher's CSPN calls alone (on the teacher's own coarse flow and affinities),
  ``loss_ms``: the loss forward + backward alone (on detached depths and poses), and
  ``ops_share = (cspn_ms + loss_ms) / median_ms``, the share of the step spent in the ops (the loss
  part also holds a little torch glue: concatenations, minima, means, one 3x3 inverse);
* ``peak_mib``: peak CUDA memory of a step.

On CUDA each op set is also timed with the whole step (teacher, nets, losses, backward, clipping,
Adam) captured in one CUDA graph per batch set and replayed (rows ``warp+graph``, ``torch+graph``):
what removes the launch and dispatch costs that dominate eager steps at this size. Graph rows use
Adam with ``capturable=True`` and leave out the LR scheduler's Python-side step; their segments and
ops parts are not measured. ``Stage.train``'s ``isfinite(loss)`` check (one host sync) is left out
of every step.

    PYTHONPATH=. python bench/bench_train_step.py --tiny     # CPU, tiny models and size, seconds
    PYTHONPATH=. python bench/bench_train_step.py --out      # GPU, JSON into bench/results/
"""
from __future__ import annotations

import logging
import statistics
import sys
import time
from pathlib import Path

import torch

from cli import entry_point

log = logging.getLogger("bench_train_step")

ROOT = Path(__file__).resolve().parents[1]
SEED_RATIO = 0.005  # SIFT seeds: a few hundred matches in 192 x 256
COLUMNS = [
    "impl", "B", "H", "W", "median_ms", "host_ms", "examples_per_s", "seg_teacher_ms", "seg_nets_ms",
    "seg_loss_ms", "seg_backward_ms", "seg_optimizer_ms", "cspn_ms", "loss_ms", "ops_share",
    "speedup_vs_torch", "speedup_vs_best_torch", "peak_mib", "error",
]  # fmt: skip
SEGMENTS = ("teacher", "nets", "loss", "backward", "optimizer")


def load_cfg(ops: str, tiny: bool, overrides=()):
    """configs/full.yaml (and configs/tiny.yaml's small models with ``tiny``) with ``ops`` set."""
    from configs import load_config

    paths = [ROOT / "configs" / "full.yaml"] + ([ROOT / "configs" / "tiny.yaml"] if tiny else [])
    return load_config(paths, [*overrides, f"ops={ops}"])


def make_batch(cfg, device: torch.device, seed: int) -> dict:
    """A synthetic batch with the keys and shapes the training loader yields."""
    B, H, W = cfg.data.batch_size, cfg.data.height, cfg.data.width
    S = len(cfg.data.offsets)
    g = torch.Generator().manual_seed(seed)
    K = torch.zeros(B, 3, 3)
    f = 0.81 * W * (1 + 0.02 * torch.randn(B, generator=g))
    K[:, 0, 0], K[:, 1, 1] = f, f
    K[:, 0, 2], K[:, 1, 2], K[:, 2, 2] = (W - 1) / 2, (H - 1) / 2, 1
    batch = {
        "image_tgt": torch.rand(B, 3, H, W, generator=g),
        "images_src": torch.rand(B, S, 3, H, W, generator=g),
        "K": K,
        "seeds": 3 * torch.randn(B, S, 2, H, W, generator=g),
        "seed_mask": (torch.rand(B, S, 1, H, W, generator=g) < SEED_RATIO).float(),
    }
    return {k: v.to(device) for k, v in batch.items()}


class _Marks:
    """Timestamps between the stages of a step: CUDA events on the GPU, perf_counter on the CPU."""

    def __init__(self, device: torch.device):
        self.cuda = device.type == "cuda"
        self.points = []

    def __call__(self):
        if self.cuda:
            e = torch.cuda.Event(enable_timing=True)
            e.record()
            self.points.append(e)
        else:
            self.points.append(time.perf_counter())

    def intervals_ms(self) -> list[float]:
        p = self.points
        if self.cuda:
            return [a.elapsed_time(b) for a, b in zip(p, p[1:])]
        return [(b - a) * 1e3 for a, b in zip(p, p[1:])]


class TrainStep:
    """The models, optimizer and step of one op set."""

    def __init__(self, cfg, device: torch.device, capturable: bool = False):
        import kernels
        import train

        self.cfg, self.device = cfg, device
        self.ops = kernels.ops(cfg.ops)
        torch.manual_seed(cfg.seed)  # the same weights for every op set
        self.sfnet = None
        if cfg.needs_sfnet:
            self.sfnet = train.build_sfnet(cfg).to(device).eval()
            for p in self.sfnet.parameters():
                p.requires_grad_(False)
        depthnet, posenet = train.build_depth_pose(cfg)
        self.depthnet, self.posenet = depthnet.to(device).train(), posenet.to(device).train()
        self.params = [p for m in (self.depthnet, self.posenet) for p in m.parameters()]
        scfg = cfg.stage3
        self.optimizer = torch.optim.Adam(
            self.params, lr=scfg.lr, weight_decay=scfg.weight_decay, capturable=capturable
        )
        # (a captured step cannot run the scheduler's Python-side update)
        self.sched = None if capturable else torch.optim.lr_scheduler.MultiStepLR(
            self.optimizer, [int(scfg.steps * 0.75)], 0.5
        )
        self.use_flow = cfg.supervision != "photometric"

    def __call__(self, batch: dict, mark=lambda: None) -> dict:
        """One training iteration, as train.py's stage-3 step and Stage.train run it."""
        from models.losses import depth_pose_loss, depth_variation
        from train import full_res_depths, sfnet_flows

        cfg, ops = self.cfg, self.ops
        mark()
        tgt = batch["image_tgt"]
        src = [batch["images_src"][:, s] for s in range(batch["images_src"].shape[1])]
        flows = None
        if self.sfnet is not None:
            with torch.no_grad():
                flows = [f.detach() for f in sfnet_flows(self.sfnet, batch)]
        mark()
        out = self.depthnet(tgt)
        depths = full_res_depths(out, tgt.shape[-2:])
        poses = [self.posenet(tgt, s_img, f)["T_src_tgt"] for s_img, f in zip(src, flows or [None] * len(src))]
        mark()
        losses = depth_pose_loss(ops, tgt, src, depths, poses, batch["K"], flows if self.use_flow else None, cfg.loss)
        losses["depth_cv"] = depth_variation(depths[0].detach())
        mark()
        self.optimizer.zero_grad(set_to_none=True)
        losses["loss"].backward()
        mark()
        torch.nn.utils.clip_grad_norm_(self.params, cfg.stage3.grad_clip)
        self.optimizer.step()
        if self.sched is not None:
            self.sched.step()
        mark()
        return losses

    def ops_parts(self, batch: dict):
        """``cspn(i)``: the teacher's CSPN calls alone; ``loss(i)``: the loss forward + backward alone."""
        from models.losses import depth_pose_loss
        from train import full_res_depths

        cfg, ops = self.cfg, self.ops
        tgt = batch["image_tgt"]
        src = [batch["images_src"][:, s] for s in range(batch["images_src"].shape[1])]
        cspn_inputs, flows = [], None
        with torch.no_grad():
            if self.sfnet is not None:
                flows = []
                for s in range(len(src)):
                    seeds, mask = batch["seeds"][:, s], batch["seed_mask"][:, s]
                    o = self.sfnet(tgt, src[s], seeds, mask)
                    flows.append(o["flow"])
                    if o["affinity"] is not None:
                        cspn_inputs.append((o["coarse"], o["affinity"], seeds, mask))
            depths = [d.detach().requires_grad_() for d in full_res_depths(self.depthnet(tgt), tgt.shape[-2:])]
            poses = [self.posenet(tgt, s, f)["T_src_tgt"].detach().requires_grad_()
                     for s, f in zip(src, flows or [None] * len(src))]  # fmt: skip
        teacher = flows if self.use_flow else None

        def cspn():
            with torch.no_grad():
                return [ops.cspn_propagate(*a, steps=self.sfnet.cspn_steps) for a in cspn_inputs]

        def loss():
            total = depth_pose_loss(ops, tgt, src, depths, poses, batch["K"], teacher, cfg.loss)["loss"]
            return torch.autograd.grad(total, depths + poses, allow_unused=True)

        return (cspn if cspn_inputs else None), loss


def bench_ops(ops: str, args, overrides=()) -> dict:
    """One row: the step of op set ``ops`` timed, its stages, and its ops part."""
    from bench._common import synchronize, time_ms

    device = args.device
    cfg = load_cfg(ops, args.tiny, overrides)
    row = {"op": "train_step", "impl": ops, "mode": "step", "B": cfg.data.batch_size, "H": cfg.data.height,
           "W": cfg.data.width, "sources": len(cfg.data.offsets), "cspn_steps": cfg.sfnet.cspn_steps,
           "supervision": cfg.supervision, "pose_input": cfg.pose.input, "dtype": "float32"}  # fmt: skip
    n_sets = 2 if args.tiny else 3
    batches = [make_batch(cfg, device, seed) for seed in range(n_sets)]
    step = TrainStep(cfg, device)
    for r in range(args.warmup):
        step(batches[r % n_sets])
    synchronize(device)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
        base = torch.cuda.memory_allocated(device)
    marks, host = [], []
    for r in range(args.reps):
        m = _Marks(device)
        t0 = time.perf_counter()
        losses = step(batches[r % n_sets], m)
        host.append((time.perf_counter() - t0) * 1e3)
        marks.append(m)
    synchronize(device)
    per_rep = [m.intervals_ms() for m in marks]  # one list of stage times per repetition
    totals = [sum(x) for x in per_rep]
    row.update(median_ms=statistics.median(totals), min_ms=min(totals), max_ms=max(totals), reps=args.reps)
    row["host_ms"] = statistics.median(host)
    row["examples_per_s"] = cfg.data.batch_size / (row["median_ms"] * 1e-3)
    for k, name in enumerate(SEGMENTS):
        row[f"seg_{name}_ms"] = statistics.median(x[k] for x in per_rep)
    if device.type == "cuda":
        row["peak_mib"] = (torch.cuda.max_memory_allocated(device) - base) / 2**20

    parts = [step.ops_parts(b) for b in batches]
    reps = max(args.reps, 3)
    row["cspn_ms"] = 0.0
    if parts[0][0] is not None:
        row["cspn_ms"] = time_ms(lambda i: parts[i][0](), n_sets, device, reps, args.warmup)["median_ms"]
    row["loss_ms"] = time_ms(lambda i: parts[i][1](), n_sets, device, reps, args.warmup)["median_ms"]
    row["ops_ms"] = row["cspn_ms"] + row["loss_ms"]
    row["ops_share"] = row["ops_ms"] / row["median_ms"]
    row["loss_value"] = float(losses["loss"].detach())  # of the last step: close for both op sets
    del step, parts, batches
    if device.type == "cuda":
        torch.cuda.empty_cache()
    return row


def bench_ops_graph(ops: str, args, overrides=()) -> dict:
    """One row: the whole step of op set ``ops`` captured in CUDA graphs (one per batch set) and replayed."""
    from bench._common import cuda_graph, time_ms

    device = args.device
    cfg = load_cfg(ops, args.tiny, overrides)
    row = {"op": "train_step", "impl": f"{ops}+graph", "mode": "step", "B": cfg.data.batch_size,
           "H": cfg.data.height, "W": cfg.data.width, "sources": len(cfg.data.offsets),
           "cspn_steps": cfg.sfnet.cspn_steps, "supervision": cfg.supervision, "pose_input": cfg.pose.input,
           "dtype": "float32"}  # fmt: skip
    n_sets = 3
    batches = [make_batch(cfg, device, seed) for seed in range(n_sets)]
    step = TrainStep(cfg, device, capturable=True)
    out = {}

    def one(i):
        out[i] = step(batches[i])

    replay = cuda_graph(one, n_sets, device, warmup=max(args.warmup, 3))
    t = time_ms(replay, n_sets, device, max(args.reps, 3), 2)
    row.update(median_ms=t["median_ms"], reps=max(args.reps, 3))
    row["examples_per_s"] = cfg.data.batch_size / (row["median_ms"] * 1e-3)
    # The graphs share one memory pool: a graph's replay may reuse memory that holds another's
    # outputs, so the loss is read right after its own graph's replay, none after it.
    replay(n_sets - 1)
    torch.cuda.synchronize(device)
    row["loss_value"] = float(out[n_sets - 1]["loss"].detach())
    del step, batches, out, replay
    torch.cuda.empty_cache()
    return row


def run(args, overrides=()) -> list[dict]:
    """Rows for ops = warp and torch, eager and (on CUDA) graph-replayed; an op set that fails is
    reported in its row's ``error``."""
    rows = []
    variants = [(ops, False) for ops in ("warp", "torch")]
    if args.device.type == "cuda":
        variants += [(ops, True) for ops in ("warp", "torch")]
    for ops, graph in variants:
        impl = f"{ops}+graph" if graph else ops
        try:
            rows.append((bench_ops_graph if graph else bench_ops)(ops, args, overrides))
        except Exception as e:  # keep the other op set's figures
            log.exception("train step %s failed", impl)
            rows.append({"op": "train_step", "impl": impl, "mode": "step", "error": f"{type(e).__name__}: {e}"})
    times = {r["impl"]: r.get("median_ms") for r in rows}
    for r in rows:
        if r.get("median_ms"):
            if times.get("torch"):
                r["speedup_vs_torch"] = times["torch"] / r["median_ms"]
            best = min((t for k, t in times.items() if k.startswith("torch") and t), default=None)
            if best:
                r["speedup_vs_best_torch"] = best / r["median_ms"]
    return rows


def _add_arguments(p):
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="config override on top of configs/full.yaml, e.g. data.batch_size=32 "
                        "(repeatable)")  # fmt: skip


@entry_point
def main(argv=None):
    # The table goes to stdout (bench._common logs it; its basicConfig would pick stderr).
    logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stdout)
    from bench._common import parse_args, print_table, write_json

    args = parse_args(__doc__.splitlines()[0], argv, _add_arguments)
    given = " ".join(sys.argv[1:] if argv is None else argv)
    if args.tiny:
        # A smoke test on shared CI cores: with more threads than free cores, OpenMP's spin-waits
        # make the CPU convolutions 10-20x slower.
        torch.set_num_threads(1)
    if "--reps" not in given:  # a step is long: fewer repetitions than an op
        args.reps = 2 if args.tiny else (20 if args.device.type == "cuda" else 3)
    if "--warmup" not in given:
        args.warmup = 1 if args.tiny else (5 if args.device.type == "cuda" else 1)
    rows = run(args, args.overrides)
    print_table(rows, COLUMNS)
    if args.tiny:
        log.info("(--tiny: CPU timings of tiny models, a smoke test, not a speed measurement)")
    write_json(args.out, "train_step", rows, args)
    return rows


if __name__ == "__main__":
    main()

"""How well the two-view geometry of one pair fixes its pose, and what a pose error does to the depth
the flow then implies (RESULTS.md, "Diagnosis").

On the training pairs of a run's dataset that translate, models/flow_pose.py's pose from: the exact
rigid flow (ground-truth depth and pose), the same with white noise, the run's SF-Net flow, the
seeds' fill with and without the homography base, and the refined SIFT seeds alone; the rotation
SF-Net's flow implies when the translation direction is the true one (Sampson residuals,
Gauss-Newton from the truth); and the whole pose that fits SF-Net's flow given the true depth
(models/pose_solver.py from the flow's pose). For each: the rotation and translation-direction errors (medians; the
rotation's 90th percentile too), and the slope of the log depth triangulated from the run's SF-Net
flow with that pose against the true log depth (median over pairs; 1 = the right relief, 0 = flat,
negative = inside out); and how the error of SF-Net's flow, of the seeds' fill it is a residual on,
and of that fill on the seeds' homography (``sfnet.fill_base``) is made: its multiple of the exact
flow and its mean vector per pair (errors that a white noise does not have). Then, for a synthetic set, frames k apart (k = 1, 2, 4, 8; every third frame
of the training sequences): the rotation error from the exact flow with 0.3 px of white noise, by
flow_pose and by OpenCV's essential matrix (RANSAC, every second pixel).

    python scripts/flow_pose_limits.py --run runs/quick [--every 2] [--no-apart]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def _rot_errors(T_est: torch.Tensor, T: torch.Tensor) -> torch.Tensor:
    R = T_est[:, :3, :3].transpose(1, 2) @ T[:, :3, :3]
    return torch.rad2deg(torch.acos(((R.diagonal(dim1=1, dim2=2).sum(-1) - 1) / 2).clamp(-1, 1)))


def _errors(T_est: torch.Tensor, T: torch.Tensor) -> tuple[float, float, float]:
    rot = _rot_errors(T_est, T)
    cos = torch.nn.functional.cosine_similarity(T_est[:, :3, 3], T[:, :3, 3], dim=1)
    return float(rot.median()), float(rot.quantile(0.9)), float(torch.rad2deg(torch.acos(cos.clamp(-1, 1))).median())


def _apart(root: Path, names: list[str], ks=(1, 2, 4, 8), noise: float = 0.3) -> None:
    """Frames k apart of the synthetic sequences ``names``: flow_pose and OpenCV's essential matrix
    on the exact flow with white noise."""
    import numpy as np

    from data.synthetic_reader import load_sequence
    from kernels.reference import rigid_flow_ref
    from models.flow_pose import flow_pose

    g = torch.Generator().manual_seed(1)
    rng = np.random.default_rng(1)
    print(f"\nframes k apart, the exact flow + {noise} px white noise: rotation error (deg, median)")
    print("| k | pairs | travel (m) | flow (px) | flow_pose | OpenCV essential matrix |\n|---|---|---|---|---|---|")
    seqs = [load_sequence(root / n) for n in names]
    for k in ks:
        D, K, T = [], [], []
        for seq in seqs:
            for i in range(0, len(seq["poses"]) - k, 3):
                Tk = np.linalg.inv(seq["poses"][i + k]) @ seq["poses"][i]
                if np.linalg.norm(Tk[:3, 3]) > 1e-3:
                    D.append(torch.from_numpy(seq["load_depth"](i)).double()[None])
                    K.append(torch.from_numpy(seq["K"]))
                    T.append(torch.from_numpy(Tk))
        D, K, T = torch.stack(D), torch.stack(K), torch.stack(T)
        exact, valid = rigid_flow_ref(D, K, T)
        noisy = exact + noise * torch.randn(exact.shape, generator=g, dtype=exact.dtype)
        ours = _rot_errors(flow_pose(noisy, K, valid=valid), T)
        H, W = D.shape[-2:]
        ys, xs = np.mgrid[0:H:2, 0:W:2]
        p = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64)
        cv = []
        for b in range(len(T)):
            q = p + exact[b].numpy()[:, ys.ravel(), xs.ravel()].T + noise * rng.standard_normal(p.shape)
            R, _ = _opencv_pose(p, q, K[b].numpy(), prob=0.999, threshold=1.0)
            cv.append(np.degrees(np.arccos(np.clip((np.trace(R.T @ T[b, :3, :3].numpy()) - 1) / 2, -1, 1))))
        flow = float((exact.norm(dim=1) * valid[:, 0]).sum() / valid.sum())
        print(f"| {k} | {len(T)} | {float(T[:, :3, 3].norm(dim=1).median()):.3f} | {flow:.1f} | "
              f"{float(ours.median()):.2f} | {float(np.median(cv)):.2f} |")


def _rotation_given(flow: torch.Tensor, K: torch.Tensor, T: torch.Tensor) -> torch.Tensor:
    """The rotation that best explains ``flow`` (Sampson residuals, Gauss-Newton from the truth) when
    the translation direction is the true one: what the flow says of the rotation alone."""
    from models.flow_pose import _sampson
    from models.transforms import axis_angle_to_matrix

    B, _, H, W = flow.shape
    ys, xs = torch.meshgrid(torch.arange(0, H, 2), torch.arange(0, W, 2), indexing="ij")
    p = torch.stack([xs.reshape(-1), ys.reshape(-1)], -1).to(flow).expand(B, -1, -1)
    q = p + flow[:, :, ys.reshape(-1), xs.reshape(-1)].transpose(1, 2)
    K_inv = torch.linalg.inv(K)
    one = torch.ones_like(p[..., :1])
    rt, rs = torch.cat([p, one], -1) @ K_inv.transpose(1, 2), torch.cat([q, one], -1) @ K_inv.transpose(1, 2)
    f = torch.stack([K[:, 0, 0], K[:, 1, 1]], -1)
    R, t = T[:, :3, :3], torch.nn.functional.normalize(T[:, :3, 3], dim=-1)
    for _ in range(10):
        r, J = _sampson(R, t, rt, rs, f)
        w = torch.where(r.abs() <= 1, torch.ones_like(r), 1 / r.abs())[..., None]
        J = J[..., :3]
        R = axis_angle_to_matrix(-torch.linalg.solve((w * J).transpose(1, 2) @ J, ((w * J) * r[..., None]).sum(1))) @ R
    out = T.clone()
    out[:, :3, :3] = R
    return out


def _relief(T_est: torch.Tensor, flow: torch.Tensor, K: torch.Tensor, depth: torch.Tensor) -> float:
    """Median over pairs of the least-squares slope of triangulated log depth on true log depth."""
    B, _, H, W = flow.shape
    ys, xs = torch.meshgrid(torch.arange(H, dtype=flow.dtype), torch.arange(W, dtype=flow.dtype), indexing="ij")
    p = torch.stack([xs.reshape(-1), ys.reshape(-1)], -1).expand(B, -1, -1)
    q = p + flow.reshape(B, 2, -1).transpose(1, 2)
    one = torch.ones_like(p[..., :1])
    K_inv = torch.linalg.inv(K)
    rt = torch.cat([p, one], -1) @ K_inv.transpose(1, 2)  # z = 1
    bs = torch.nn.functional.normalize(torch.cat([q, one], -1) @ K_inv.transpose(1, 2), dim=-1)
    Rrt = rt @ T_est[:, :3, :3].transpose(1, 2)
    a = torch.linalg.cross(bs, Rrt, dim=-1)
    b = torch.linalg.cross(bs, T_est[:, None, :3, 3].expand_as(bs), dim=-1)
    z = -(a * b).sum(-1) / (a * a).sum(-1).clamp_min(1e-12)  # depth of z_s b_s = z R r_t + t
    slopes = []
    for i in range(B):
        d = depth[i].reshape(-1)
        m = (z[i] > 0.05) & (z[i] < 50) & (d > 0)
        if m.sum() < 100:
            continue
        x, y = d[m].log(), z[i][m].log()
        x, y = x - x.mean(), y - y.mean()
        slopes.append(float((x * y).sum() / (x * x).sum()))
    return float(torch.tensor(slopes).median()) if slopes else float("nan")


def _opencv_pose(p, q, K, prob: float, threshold: float, inliers: bool = False):
    """R, t (unit) from OpenCV's essential matrix (RANSAC) and recoverPose on the matches p -> q (N, 2),
    with recoverPose on RANSAC's inliers only when ``inliers``; (None, None) where no model is found."""
    import cv2

    E, inl = cv2.findEssentialMat(p, q, K, method=cv2.RANSAC, prob=prob, threshold=threshold)
    if E is None or E.shape[0] < 3:
        return None, None
    _, R, t, _ = cv2.recoverPose(E[:3], p, q, K, mask=inl) if inliers else cv2.recoverPose(E[:3], p, q, K)
    return R, t


def _essential(S: torch.Tensor, M: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """T (N, 4, 4) with a unit translation from OpenCV's essential matrix (RANSAC, 0.5 px) and
    recoverPose on each pair's seeds; the identity where a pair has fewer than 5 seeds or no model."""
    import numpy as np

    out = torch.eye(4, dtype=torch.float64).repeat(len(S), 1, 1)
    for b in range(len(S)):
        ys, xs = torch.nonzero(M[b, 0] > 0.5, as_tuple=True)
        if len(ys) < 5:
            continue
        p = torch.stack([xs, ys], -1).double()
        q = p + S[b][:, ys, xs].T
        R, t = _opencv_pose(p.numpy(), q.numpy(), K[b].numpy().astype(np.float64), prob=0.9999, threshold=0.5,
                            inliers=True)
        if R is not None:
            out[b, :3, :3], out[b, :3, 3] = torch.from_numpy(R), torch.from_numpy(t[:, 0])
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True, help="a run folder with config.yaml and stage1.pt (SF-Net)")
    ap.add_argument("--every", type=int, default=2, help="use every n-th training sample")
    ap.add_argument("--no-apart", action="store_true", help="skip the table of frames k apart")
    ap.add_argument("--noise", type=float, nargs="*", default=[0.05, 0.15, 0.3], help="white noise levels, px")
    ap.add_argument("--radius", type=float, nargs="*", default=[2, 4, 8],
                    help="SF-Net's flow only within these distances of a seed, px (loss.flow_seed_radius)")
    a = ap.parse_args(argv)

    from configs import load_run_config
    from kernels.reference import rigid_flow_ref
    from models.flow_pose import flow_pose
    from training.checkpoint import load_checkpoint
    from training.datasets import WithSeeds, build_dataset, compute_seeds, dataset_root
    from training.networks import build_sfnet, sfnet_flows
    from training.runtime import Runtime

    run = Path(a.run)
    cfg = load_run_config(run / "config.yaml")
    rt = Runtime("cpu", single=True)
    root = dataset_root(cfg, rt)
    base = build_dataset(cfg, root, "train")
    ds = WithSeeds(base, compute_seeds(cfg, base, root, rt))
    sfnet = build_sfnet(cfg)
    sfnet.load_state_dict(load_checkpoint(run / "stage1.pt", cfg)["models"]["sfnet"])
    sfnet.eval()
    items = [ds[i] for i in range(0, len(ds), a.every)]
    batch = {k: torch.stack([it[k] for it in items])
             for k in ("image_tgt", "images_src", "seeds", "seed_mask", "K", "depth_tgt", "T_src_tgt")}
    with torch.no_grad():
        flows = sfnet_flows(sfnet, batch)
    parts = {k: [] for k in ("F", "K", "D", "T", "S", "M")}
    for s, f in enumerate(flows):
        moving = batch["T_src_tgt"][:, s, :3, 3].norm(dim=1) > 1e-3
        for k, v in (("F", f), ("K", batch["K"]), ("D", batch["depth_tgt"]), ("T", batch["T_src_tgt"][:, s]),
                     ("S", batch["seeds"][:, s]), ("M", batch["seed_mask"][:, s])):
            parts[k].append(v[moving])
    F, K, D, T, S, M = (torch.cat(parts[k]).double() for k in ("F", "K", "D", "T", "S", "M"))
    exact, valid = rigid_flow_ref(D, K, T)
    g = torch.Generator().manual_seed(0)
    rows = [("exact rigid flow", flow_pose(exact, K, valid=valid))]
    for n in a.noise:
        noisy = exact + n * torch.randn(exact.shape, generator=g, dtype=exact.dtype)
        rows.append((f"exact + {n} px white noise", flow_pose(noisy, K, valid=valid)))
    rows.append(("SF-Net's flow", flow_pose(F, K)))
    from models.sfnet import seed_prior

    fill = seed_prior(S.float(), M.float()).double()
    hfill = seed_prior(S.float(), M.float(), "homography").double()
    rows.append(("the seeds' fill (SF-Net's prior)", flow_pose(fill, K)))
    rows.append(("the seeds' homography + the fill of its residual", flow_pose(hfill, K)))
    rows.append(("refined SIFT seeds only", flow_pose(S, K, valid=M, stride=1)))
    from models.losses import near_seeds

    for r in a.radius:  # the pixels the berHu term counts with loss.flow_seed_radius r
        rows.append((f"SF-Net's flow within {r:g} px of a seed", flow_pose(F, K, valid=near_seeds(M, r), stride=1)))
    rows.append(("refined SIFT seeds only, OpenCV essential matrix (RANSAC 0.5 px) + recoverPose", _essential(S, M, K)))
    from models.pose_solver import solve_pose

    # given the true depth the 6-dof fit of SF-Net's flow, from the flow's pose: what any solver of this
    # flow can do with a perfect depth
    rows.append(("SF-Net's flow, the whole pose given the true depth", solve_pose(
        D.clamp_min(1e-3), F, K, flow_pose(F, K, D.clamp_min(1e-3), valid=(D > 0).double()), valid=(D > 0).double(), iters=10)))
    rows.append(("the true pose", T))
    rows.append(("SF-Net's flow, rotation given the true direction", _rotation_given(F, K, T)))
    epe = float((F - exact).norm(dim=1)[valid[:, 0] > 0].mean())
    v = valid[:, 0] > 0
    print(f"{len(T)} translating training pairs of {cfg.data.dataset}/{cfg.data.preset}; SF-Net EPE {epe:.2f} px "
          f"(all pixels, no occlusion test); relief = slope of log depth from SF-Net's flow with that pose")
    for name, flow in (("SF-Net's flow", F), ("the seeds' fill", fill), ("the seeds' homography + fill", hfill)):
        err = flow - exact
        scale = torch.tensor([float((exact[b][:, v[b]] * err[b][:, v[b]]).sum() / exact[b][:, v[b]].square().sum())
                              for b in range(len(F))])
        bias = err.mul(v[:, None]).sum((2, 3)) / v.sum((1, 2))[:, None].clamp_min(1)
        print(f"{name}: EPE {float(err.norm(dim=1)[v].mean()):.3f} px; per pair, the error's least-squares multiple "
              f"of the exact flow {scale.median():+.3f} (median; p10 {scale.quantile(0.1):+.3f}) and its mean "
              f"vector {bias.norm(dim=1).median():.2f} px (median length)")
    print("| pose from | rot. (deg) | rot. p90 (deg) | transl. (deg) | relief |\n|---|---|---|---|---|")
    for name, T_est in rows:
        r, r90, t = _errors(T_est, T)
        print(f"| {name} | {r:.3f} | {r90:.3f} | {t:.1f} | {_relief(T_est, F, K, D):.2f} |")
    if cfg.data.dataset == "synthetic" and not a.no_apart:
        from data.synthetic_reader import read_splits

        _apart(Path(root), read_splits(root)["train"])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

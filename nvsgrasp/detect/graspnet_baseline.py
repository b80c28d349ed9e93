"""graspnet-baseline (GraspNet-1Billion's network, the paper's detector) in plain PyTorch.

Architecture and decoding after graspnet-baseline's ``models/`` (sizes and state-dict key names:
docs/detect.md, graspnet_baseline). **Not checked against real weights here**: the checkpoints
(``checkpoint-rs.tar`` / ``checkpoint-kn.tar``) are distributed only through a file host this project
cannot depend on.
What is tested: the state dict of a fresh instance has exactly the documented key names and
shapes, and :func:`decode` turns hand-made head outputs into the right grasps.

Pipeline (camera frame, metres):

* PointNet++ backbone: SA1 2048 centres r 0.04 × 64, SA2 1024 r 0.1 × 32, SA3 512 r 0.2 × 16,
  SA4 256 r 0.3 × 16, each grouping ``[Δxyz / r, features]`` (FPS from index 0, ball query = first
  k in-ball points in index order, padded with the first); FP1 (SA4 → SA3) and FP2 (SA3 → SA2),
  three-nearest-neighbour interpolation with weights 1/(d + 1e-8), input ``[interpolated, skip]``.
  Every shared-MLP layer is Conv(1×1, no bias) → BN → ReLU. Seeds = the 1024 SA2 points.
* ApproachNet: 256 → 256 → 302 → 302 (2 objectness logits + 300 view scores); the best view's
  direction v (Fibonacci sphere of 300 views) gives the approach −v.
* CloudCrop: per seed and each of 4 cylinder heights, the first 64 input points inside the
  cylinder of radius 0.05 along the approach (x ∈ (−0.02, h)), in the grasp frame; MLP
  3 → 64 → 128 → 256; max-pool.
* OperationNet (12 scores, 12 angle-class logits, 12 widths per seed and depth) and ToleranceNet
  (12 per seed and depth): 256 → 128 → 128 → out.

The input is the camera frame (docs/detect.md): the detector converts the z-up cloud with the view's
camera pose if it is given, else with a virtual camera looking at the cloud from 0.6 m at 50°
elevation (documented choice; the network was trained on real camera frames).
"""

from __future__ import annotations

from itertools import pairwise
from pathlib import Path

import numpy as np
import torch
from torch import nn

from nvsgrasp.detect.pointnet2 import ball_query, farthest_point_sample, squared_distances
from nvsgrasp.grasps import GraspSet

__all__ = [
    "GraspNetBaseline",
    "GraspNetBaselineDetector",
    "decode",
    "expected_state_dict_shapes",
    "grasp_views",
    "load_checkpoint",
    "viewpoint_to_matrix",
]

NUM_VIEW, NUM_ANGLE, NUM_DEPTH = 300, 12, 4
CYLINDER_RADIUS, HMIN, HMAX_LIST = 0.05, -0.02, (0.01, 0.02, 0.03, 0.04)
GRASP_MAX_WIDTH = 0.1
GRASP_MAX_TOLERANCE = 0.05
GRASP_HEIGHT = 0.02
SA_SPECS = (  # (centres, radius, samples, mlp without the +3 input)
    (2048, 0.04, 64, (0, 64, 64, 128)),
    (1024, 0.1, 32, (128, 128, 128, 256)),
    (512, 0.2, 16, (256, 128, 128, 256)),
    (256, 0.3, 16, (256, 128, 128, 256)),
)
FP_SPECS = ((512, 256, 256), (512, 256, 256))


class _BN(nn.Module):
    def __init__(self, c):
        super().__init__()
        self.bn = nn.BatchNorm2d(c)


class _ConvBNReLU(nn.Module):
    def __init__(self, c_in, c_out):
        super().__init__()
        self.conv = nn.Conv2d(c_in, c_out, 1, bias=False)
        self.bn = _BN(c_out)

    def forward(self, x):
        return torch.relu(self.bn.bn(self.conv(x)))


class _SharedMLP(nn.Sequential):
    """Layers named ``layer{i}`` with ``conv`` and ``bn.bn`` (pointnet2 SharedMLP's key layout)."""

    def __init__(self, dims):
        super().__init__()
        for i, (a, b) in enumerate(pairwise(dims)):
            self.add_module(f"layer{i}", _ConvBNReLU(a, b))


class _SA(nn.Module):
    def __init__(self, npoint, radius, nsample, mlp):
        super().__init__()
        self.npoint, self.radius, self.nsample = npoint, radius, nsample
        self.mlp_module = _SharedMLP((mlp[0] + 3, *mlp[1:]))

    def forward(self, xyz, feat):
        """xyz (N, 3), feat (N, C) or None -> centres (M, 3), features (M, C'), centre indices."""
        idx_c = torch.as_tensor(farthest_point_sample(xyz, self.npoint, 0), device=xyz.device)
        ctr = xyz[idx_c]
        nb = ball_query(xyz, ctr, [self.radius], self.nsample, self_loop=False).index[0]
        g = (xyz[nb] - ctr[:, None]) / self.radius  # (M, k, 3)
        if feat is not None:
            g = torch.cat([g, feat[nb]], -1)
        h = self.mlp_module(g.permute(2, 0, 1)[None])  # (1, C', M, k)
        return ctr, h[0].amax(-1).T, idx_c


class _FP(nn.Module):
    def __init__(self, dims):
        super().__init__()
        self.mlp = _SharedMLP(dims)

    def forward(self, xyz_dst, xyz_src, feat_dst, feat_src):
        d2 = squared_distances(xyz_dst, xyz_src)
        nn_idx = torch.topk(d2, 3, dim=1, largest=False).indices
        d = torch.linalg.norm(xyz_src[nn_idx] - xyz_dst[:, None], dim=-1)
        w = 1.0 / (d + 1e-8)
        w = w / w.sum(1, keepdim=True)
        interp = (feat_src[nn_idx] * w[..., None]).sum(1)
        h = torch.cat([interp, feat_dst], -1)
        return self.mlp(h.T[None, :, :, None])[0, :, :, 0].T


class _Backbone(nn.Module):
    def __init__(self):
        super().__init__()
        for i, spec in enumerate(SA_SPECS, 1):
            self.add_module(f"sa{i}", _SA(*spec))
        self.fp1 = _FP(FP_SPECS[0])
        self.fp2 = _FP(FP_SPECS[1])

    def forward(self, xyz):
        x1, f1, _ = self.sa1(xyz, None)
        x2, f2, _ = self.sa2(x1, f1)
        x3, f3, _ = self.sa3(x2, f2)
        x4, f4, _ = self.sa4(x3, f3)
        f3 = self.fp1(x3, x4, f3, f4)
        f2 = self.fp2(x2, x3, f2, f3)
        return x2, f2  # 1024 seeds, 256-d


class _ApproachNet(nn.Module):
    def __init__(self, num_view=NUM_VIEW, c=256):
        super().__init__()
        self.conv1 = nn.Conv1d(c, c, 1)
        self.conv2 = nn.Conv1d(c, 2 + num_view, 1)
        self.conv3 = nn.Conv1d(2 + num_view, 2 + num_view, 1)
        self.bn1 = nn.BatchNorm1d(c)
        self.bn2 = nn.BatchNorm1d(2 + num_view)

    def forward(self, f):  # f (1, 256, S)
        h = torch.relu(self.bn1(self.conv1(f)))
        h = torch.relu(self.bn2(self.conv2(h)))
        return self.conv3(h)  # (1, 302, S)


class _ViewEstimator(nn.Module):
    def __init__(self):
        super().__init__()
        self.backbone = _Backbone()
        self.vpmodule = _ApproachNet()


class _CloudCrop(nn.Module):
    def __init__(self):
        super().__init__()
        self.mlps = _SharedMLP((3, 64, 128, 256))

    def forward(self, seeds, R, cloud, nsample=64, chunk=128):
        """seeds (S, 3), R (S, 3, 3) grasp frames, cloud (N, 3) -> (S, 256, NUM_DEPTH)."""
        out = []
        for s in range(0, len(seeds), chunk):
            c, r = seeds[s : s + chunk], R[s : s + chunk]
            local = torch.einsum("snj,sji->sni", cloud[None] - c[:, None], r)  # (s, N, 3) = R^T (p - c)
            radial = local[..., 1] ** 2 + local[..., 2] ** 2 < CYLINDER_RADIUS**2
            feats = []
            for h in HMAX_LIST:
                inside = radial & (local[..., 0] > HMIN) & (local[..., 0] < h)
                # First nsample inside points in index order, padded with the first (0 if none).
                order = torch.cumsum(inside, 1)
                rank = torch.where(inside, order - 1, torch.full_like(order, nsample))
                key = torch.where(rank < nsample, rank, torch.full_like(rank, nsample))
                sel = torch.full((len(c), nsample + 1), 0, dtype=torch.long, device=cloud.device)
                sel.scatter_(1, key, torch.arange(cloud.shape[0], device=cloud.device).expand_as(key))
                sel = sel[:, :nsample]
                cnt = inside.sum(1).clamp(max=nsample)
                pad = torch.arange(nsample, device=cloud.device)[None] >= cnt[:, None]
                sel = torch.where(pad, sel[:, :1], sel)
                g = torch.gather(local, 1, sel[..., None].expand(-1, -1, 3))  # (s, k, 3)
                feats.append(g)
            g = torch.stack(feats, 1).reshape(len(c) * NUM_DEPTH, nsample, 3)
            h = self.mlps(g.permute(2, 0, 1)[None])[0].amax(-1)  # (256, s*4)
            out.append(h.T.reshape(len(c), NUM_DEPTH, -1).permute(0, 2, 1))
        return torch.cat(out, 0)


class _Head(nn.Module):
    def __init__(self, c_out, c_in=256):
        super().__init__()
        self.conv1 = nn.Conv1d(c_in, 128, 1)
        self.conv2 = nn.Conv1d(128, 128, 1)
        self.conv3 = nn.Conv1d(128, c_out, 1)
        self.bn1 = nn.BatchNorm1d(128)
        self.bn2 = nn.BatchNorm1d(128)

    def forward(self, x):  # (1, 256, L)
        h = torch.relu(self.bn1(self.conv1(x)))
        h = torch.relu(self.bn2(self.conv2(h)))
        return self.conv3(h)


class _GraspGenerator(nn.Module):
    def __init__(self):
        super().__init__()
        self.crop = _CloudCrop()
        self.operation = _Head(3 * NUM_ANGLE)
        self.tolerance = _Head(NUM_ANGLE)


class GraspNetBaseline(nn.Module):
    """graspnet-baseline's ``GraspNet`` at test time; state-dict keys as docs/detect.md lists them."""

    def __init__(self):
        super().__init__()
        self.view_estimator = _ViewEstimator()
        self.grasp_generator = _GraspGenerator()

    @torch.no_grad()
    def forward_heads(self, cloud: torch.Tensor) -> dict[str, torch.Tensor]:
        """Head outputs for one camera-frame cloud (N, 3) (N = 20000 in the baseline).

        Returns:
            dict: ``seed_xyz`` (S, 3), ``objectness`` (S, 2), ``view_xyz`` (S, 3) best view,
            ``score``/``angle_logits``/``width``/``tolerance`` (12, S, 4).
        """
        seeds, f = self.view_estimator.backbone(cloud)
        vp = self.view_estimator.vpmodule(f.T[None])[0]  # (302, S)
        objectness, view_score = vp[:2].T, vp[2:].T
        views = torch.as_tensor(grasp_views(NUM_VIEW), dtype=cloud.dtype, device=cloud.device)
        view_xyz = views[view_score.argmax(1)]
        R = torch.as_tensor(viewpoint_to_matrix(-view_xyz.cpu().numpy(), np.zeros(len(seeds))),
                            dtype=cloud.dtype, device=cloud.device)
        vpf = self.grasp_generator.crop(seeds, R, cloud)  # (S, 256, 4)
        x = vpf.permute(1, 0, 2).reshape(1, 256, -1)
        op = self.grasp_generator.operation(x)[0].reshape(3 * NUM_ANGLE, len(seeds), NUM_DEPTH)
        tol = self.grasp_generator.tolerance(x)[0].reshape(NUM_ANGLE, len(seeds), NUM_DEPTH)
        return {
            "seed_xyz": seeds, "objectness": objectness, "view_xyz": view_xyz,
            "score": op[:NUM_ANGLE], "angle_logits": op[NUM_ANGLE : 2 * NUM_ANGLE],
            "width": op[2 * NUM_ANGLE :], "tolerance": tol,
        }


def expected_state_dict_shapes() -> dict[str, tuple[int, ...]]:
    """Every key and shape of the ``model_state_dict`` (docs/detect.md), written out by rule.

    Built from the documented layer sizes, not from a module instance, so that a test can compare
    the two.
    """
    out: dict[str, tuple[int, ...]] = {}

    def bn(prefix, c):
        for k in ("weight", "bias", "running_mean", "running_var"):
            out[f"{prefix}.{k}"] = (c,)
        out[f"{prefix}.num_batches_tracked"] = ()

    def shared(prefix, dims):
        for i, (a, b) in enumerate(pairwise(dims)):
            out[f"{prefix}.layer{i}.conv.weight"] = (b, a, 1, 1)
            bn(f"{prefix}.layer{i}.bn.bn", b)

    def conv1d(prefix, a, b):
        out[f"{prefix}.weight"] = (b, a, 1)
        out[f"{prefix}.bias"] = (b,)

    bb = "view_estimator.backbone"
    for i, (_, _, _, mlp) in enumerate(SA_SPECS, 1):
        shared(f"{bb}.sa{i}.mlp_module", (mlp[0] + 3, *mlp[1:]))
    shared(f"{bb}.fp1.mlp", FP_SPECS[0])
    shared(f"{bb}.fp2.mlp", FP_SPECS[1])
    vp = "view_estimator.vpmodule"
    conv1d(f"{vp}.conv1", 256, 256)
    conv1d(f"{vp}.conv2", 256, 2 + NUM_VIEW)
    conv1d(f"{vp}.conv3", 2 + NUM_VIEW, 2 + NUM_VIEW)
    bn(f"{vp}.bn1", 256)
    bn(f"{vp}.bn2", 2 + NUM_VIEW)
    shared("grasp_generator.crop.mlps", (3, 64, 128, 256))
    for name, c_out in (("operation", 3 * NUM_ANGLE), ("tolerance", NUM_ANGLE)):
        p = f"grasp_generator.{name}"
        conv1d(f"{p}.conv1", 256, 128)
        conv1d(f"{p}.conv2", 128, 128)
        conv1d(f"{p}.conv3", 128, c_out)
        bn(f"{p}.bn1", 128)
        bn(f"{p}.bn2", 128)
    return out


def grasp_views(n: int = NUM_VIEW) -> np.ndarray:
    """(n, 3) unit view directions on a Fibonacci sphere, z_i = (2i + 1)/n − 1 (baseline's template)."""
    phi = (np.sqrt(5) - 1) / 2
    i = np.arange(n)
    z = (2 * i + 1) / n - 1
    r = np.sqrt(1 - z**2)
    return np.stack([r * np.cos(2 * np.pi * i * phi), r * np.sin(2 * np.pi * i * phi), z], axis=1)


def viewpoint_to_matrix(approach: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """GraspNet rotations from approach vectors (N, 3) and in-plane angles (N,) (docs/evaluate.md §1.1).

    x = normalise(approach); y0 = normalise([−x_y, x_x, 0]) ([0, 1, 0] if that is zero);
    z0 = x × y0; R = [x y0 z0] · Rx(angle).
    """
    x = np.asarray(approach, np.float64)
    x = x / np.linalg.norm(x, axis=1, keepdims=True)
    y = np.stack([-x[:, 1], x[:, 0], np.zeros(len(x))], axis=1)
    ny = np.linalg.norm(y, axis=1)
    y[ny == 0] = [0.0, 1.0, 0.0]
    y = y / np.linalg.norm(y, axis=1, keepdims=True)
    z = np.cross(x, y)
    R2 = np.stack([x, y, z], axis=2)
    c, s = np.cos(angle), np.sin(angle)
    R1 = np.zeros((len(x), 3, 3))
    R1[:, 0, 0] = 1
    R1[:, 1, 1], R1[:, 1, 2], R1[:, 2, 1], R1[:, 2, 2] = c, -s, s, c
    return R2 @ R1


def decode(heads: dict) -> GraspSet:
    """Grasps from head outputs, as graspnet-baseline's ``pred_decode`` (docs/detect.md).

    Per seed and depth: angle class = argmax of the 12 angle logits (angle = class·π/12), and the
    score, width and tolerance of that class; then the depth class = argmax of that score over the
    4 depths (depth = (class + 1)·0.01 m). Seeds whose objectness argmax is not 1 are dropped.
    Score = score·tolerance/0.05; width = clip(1.2·width, 0, 0.1); approach = −view;
    translation = seed; height 0.02; object_id −1.

    Args:
        heads: numpy or torch arrays as returned by :meth:`GraspNetBaseline.forward_heads`.

    Returns:
        GraspSet in the cloud's (camera) frame.
    """
    h = {k: (v.detach().cpu().numpy() if isinstance(v, torch.Tensor) else np.asarray(v)) for k, v in heads.items()}
    score, ang, width, tol = h["score"], h["angle_logits"], h["width"], h["tolerance"]  # (12, S, 4)
    a_cls = ang.argmax(0)  # (S, 4)
    pick = lambda arr, ix: np.take_along_axis(arr, ix[None], 0)[0]
    sc, wd, tl = pick(score, a_cls), pick(width, a_cls), pick(tol, a_cls)  # (S, 4)
    d_cls = sc.argmax(1)  # (S,)
    rows = np.arange(len(d_cls))
    sc, wd, tl, a_cls = sc[rows, d_cls], wd[rows, d_cls], tl[rows, d_cls], a_cls[rows, d_cls]
    keep = h["objectness"].argmax(1) == 1
    R = viewpoint_to_matrix(-h["view_xyz"], a_cls * np.pi / NUM_ANGLE)
    return GraspSet.create(
        rotation=R[keep], translation=h["seed_xyz"][keep], width=np.clip(1.2 * wd, 0, GRASP_MAX_WIDTH)[keep],
        score=(sc * tl / GRASP_MAX_TOLERANCE)[keep], depth=((d_cls + 1) * 0.01)[keep], height=GRASP_HEIGHT,
        object_id=-1, detector="graspnet_baseline",
    )


def load_checkpoint(path: str | Path | None) -> GraspNetBaseline:
    """A :class:`GraspNetBaseline` with the checkpoint's ``model_state_dict`` loaded strictly.

    Raises:
        FileNotFoundError: one line naming the missing file (or saying none was configured).
        ValueError: the file is not a graspnet-baseline checkpoint (names the first bad keys).
    """
    if path is None:
        raise FileNotFoundError(
            "graspnet_baseline: no checkpoint configured; set detect.graspnet_baseline.checkpoint to checkpoint-rs.tar or "
            "checkpoint-kn.tar (graspnet-baseline's pretrained weights)"
        )
    p = Path(path).expanduser()
    if not p.is_file():
        raise FileNotFoundError(f"graspnet_baseline: checkpoint file {p} not found (detect.graspnet_baseline.checkpoint)")
    try:
        ckpt = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure means a bad file
        raise ValueError(f"graspnet_baseline: {p} cannot be read as a torch checkpoint ({type(exc).__name__})") from None
    sd = ckpt.get("model_state_dict") if isinstance(ckpt, dict) else None
    if sd is None:
        raise ValueError(f"graspnet_baseline: {p} has no 'model_state_dict' entry")
    model = GraspNetBaseline()
    missing, unexpected = model.load_state_dict(sd, strict=False)
    if missing or unexpected:
        raise ValueError(f"graspnet_baseline: {p} does not match the architecture: missing {missing[:3]}, "
                         f"unexpected {unexpected[:3]}")
    return model.eval()


class GraspNetBaselineDetector:
    """graspnet-baseline on a z-up cloud via a camera frame (see the module docstring)."""

    name = "graspnet_baseline"
    keep_table = False
    min_points = 2048

    def __init__(self):
        self._model: tuple[str, GraspNetBaseline] | None = None

    def detect(self, points: np.ndarray, colors: np.ndarray | None, cfg, T_scene_cam: np.ndarray | None = None) -> GraspSet:
        """Grasps for ``points`` (N, 3) z-up frame; ``T_scene_cam`` the view's camera pose, if known."""
        from nvsgrasp.detect.base import check_points, sample_points
        from nvsgrasp.device import resolve_device
        from nvsgrasp.geometry import invert, look_at, transform_points

        if self._model is None or self._model[0] != str(cfg.graspnet_baseline.checkpoint):
            self._model = (str(cfg.graspnet_baseline.checkpoint), load_checkpoint(cfg.graspnet_baseline.checkpoint))
        model = self._model[1]
        pts = check_points(points)
        if len(pts) == 0:
            return GraspSet.empty()
        rng = np.random.default_rng(cfg.seed)
        # The baseline duplicates points when there are fewer than num_points (docs/detect.md).
        idx = sample_points(len(pts), cfg.num_points, rng, min_points=cfg.num_points)
        x = pts[idx]
        if T_scene_cam is None:
            c = x.mean(0).astype(np.float64)
            eye = c + 0.6 * np.array([-np.cos(np.deg2rad(50)), 0.0, np.sin(np.deg2rad(50))])
            T_scene_cam = look_at(eye, c)
        cam = transform_points(invert(T_scene_cam), x).astype(np.float32)
        dev = resolve_device(cfg.device, "detect.device")
        model = model.to(dev)
        gs = decode(model.forward_heads(torch.from_numpy(cam).to(dev))).transformed(T_scene_cam)
        gs = gs.subset(gs.score >= cfg.min_score).sorted_by_score()
        return gs.subset(np.arange(min(len(gs), cfg.max_grasps_per_view)))

"""The network: Contact-GraspNet's modules with the cgn-pytorch 0.4.3 layout, the literal reference
forward (:meth:`ContactGraspNetModel.forward_reference`), the CPU-fast equivalent
(:class:`FastContactGraspNet`) and the once-per-process loading of the checkpoint."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from itertools import pairwise

import numpy as np
import torch
from torch import nn

from nvsgrasp.detect.pointnet2 import ball_query, farthest_point_sample, knn_interpolate

#: Distance from the Panda hand base to the contact (finger-tip) plane, m. The value the
#: network was trained with and ``forward``/``inference`` default to; the config's 0.035 is unused
#: (docs/detect.md, Conventions at the boundary).
GRIPPER_DEPTH_M = 0.1034


#: Width clamp of the width head in ``forward``'s defaults (the training path), m.
WIDTH_CLAMP_M = 0.08


# Architecture of the checkpoint (checkpoints/config.yaml; docs/detect.md, Architecture).
SA_CENTRES = (2048, 512, 128)


SA_RADII = ((0.02, 0.04, 0.08), (0.04, 0.08, 0.16), (0.08, 0.16, 0.32))


SA_MLPS = (
    ((32, 32, 64), (64, 64, 128), (64, 96, 128)),
    ((64, 64, 128), (128, 128, 256), (128, 128, 256)),
    ((64, 64, 128), (128, 128, 256), (128, 128, 256)),
)


SA_NEIGHBOURS = 64


#: Fewest distinct input points the detector runs on (docs/detect.md): the centres of the coarsest
#: level. Below it every level, the coarsest included, is made of repeated points and the network
#: scores copies of one point at ~1.0; the detector then returns no grasps, with a warning.
MIN_DISTINCT_POINTS = SA_CENTRES[-1]


SA_FINAL_MLP = (640, 256, 512, 1024)


FP_MLPS = ((1280, 256, 256), (896, 256, 128), (448, 128, 128, 128))


HEAD_OUT = (1, 3, 3, 1)


HEAD_DROPOUT = (0.5, 0.7, 0.7, 0.0)


HEAD_HIDDEN = 128


BN_EPS = 1e-5


def _mlp(dims: tuple[int, ...] | list[int]) -> nn.Sequential:
    """Blocks Linear → ReLU → BatchNorm1d; keys ``{block}.0`` (Linear) and ``{block}.2`` (BN)."""
    return nn.Sequential(
        *[nn.Sequential(nn.Linear(a, b), nn.ReLU(), nn.BatchNorm1d(b, eps=BN_EPS)) for a, b in pairwise(dims)]
    )


class _LocalNN(nn.Module):
    def __init__(self, dims):
        super().__init__()
        self.local_nn = _mlp(dims)


class _SAScale(nn.Module):
    def __init__(self, dims):
        super().__init__()
        self.conv = _LocalNN(dims)


class _FeatProp(nn.Module):
    def __init__(self, dims):
        super().__init__()
        self.nn = _mlp(dims)


@dataclass
class RawPrediction:
    """Per-level-1-point network outputs, in the (centred) network input frame.

    Attributes:
        contact: (M, 3) float32 contact points (level-1 FPS points), input frame.
        score_logit: (M,) float32.
        z1: (M, 3) raw closing-direction head output (not normalised).
        z2: (M, 3) raw approach head output.
        width_raw: (M,) raw width head output (before any clamp).
        fps_index: list of the FPS index arrays used at each level.
        timings: seconds per phase (fast path only).
    """

    contact: torch.Tensor
    score_logit: torch.Tensor
    z1: torch.Tensor
    z2: torch.Tensor
    width_raw: torch.Tensor
    fps_index: list[np.ndarray]
    timings: dict[str, float] = field(default_factory=dict)


def _fps_levels(points: torch.Tensor, rng: np.random.Generator | None, fps_index=None) -> list[np.ndarray]:
    """FPS indices for all three levels (random start per level from ``rng``), or the given ones."""
    if fps_index is not None:
        return [np.asarray(i, dtype=np.int64) for i in fps_index]
    out = []
    pos = points.detach().cpu().numpy()
    for m in SA_CENTRES:
        start = int(rng.integers(len(pos))) if rng is not None else 0
        idx = farthest_point_sample(pos, m, start)
        out.append(idx)
        pos = pos[idx]
    return out


class ContactGraspNetModel(nn.Module):
    """The checkpoint's modules, named so that its ``state_dict`` loads with ``strict=True``.

    Key layout (docs/detect.md): ``set_abstract_msg.{level}.{scale}.conv.local_nn.{block}.{0,2}``,
    ``set_abstract_final.{block}.{0,2}`` (unused at inference), ``feat_prop.{0,1,2}.nn.{block}.{0,2}``,
    ``multihead.{0..3}.{0 conv1, 1 BN, 2 dropout, 3 conv2}``.
    """

    def __init__(self):
        super().__init__()
        levels = []
        c_in = 0
        for mlps in SA_MLPS:
            levels.append(nn.ModuleList([_SAScale((c_in + 3, *mlp)) for mlp in mlps]))
            c_in = sum(mlp[-1] for mlp in mlps)
        self.set_abstract_msg = nn.ModuleList(levels)
        self.set_abstract_final = _mlp(SA_FINAL_MLP)
        self.feat_prop = nn.ModuleList([_FeatProp(d) for d in FP_MLPS])
        c_head = 3 + FP_MLPS[-1][-1]
        self.multihead = nn.ModuleList(
            [
                nn.Sequential(
                    nn.Conv1d(c_head, HEAD_HIDDEN, 1), nn.BatchNorm1d(HEAD_HIDDEN, eps=BN_EPS),
                    nn.Dropout(p), nn.Conv1d(HEAD_HIDDEN, out, 1),
                )
                for out, p in zip(HEAD_OUT, HEAD_DROPOUT)
            ]
        )

    @torch.no_grad()
    def forward_reference(
        self,
        points: torch.Tensor,
        rng: np.random.Generator | None = None,
        fps_index: list[np.ndarray] | None = None,
        grouping: str = "index",
        self_loop: bool = True,
        message_order: str = "features_first",
        block_order: str = "relu_bn",
    ) -> RawPrediction:
        """Literal forward pass (slow, for tests). ``points`` (N, 3) is the centred, shuffled cloud.

        The keyword switches other than ``rng``/``fps_index`` exist to demonstrate the conventions:
        the defaults are the ones the weights were trained with; ``grouping="nearest"``,
        ``self_loop=False``, ``message_order="xyz_first"`` and ``block_order="bn_relu"`` are wrong.
        """
        fps = _fps_levels(points, rng, fps_index)

        def run_mlp(seq: nn.Sequential, x: torch.Tensor) -> torch.Tensor:
            for blk in seq:
                lin, _, bn = blk
                x = lin(x)
                x = bn(torch.relu(x)) if block_order == "relu_bn" else torch.relu(bn(x))
            return x

        pos, feat = points, None
        skips = []
        for level, modules in enumerate(self.set_abstract_msg):
            ctr_idx = torch.as_tensor(fps[level], device=points.device)
            ctr = pos[ctr_idx]
            bq = ball_query(pos, ctr, SA_RADII[level], SA_NEIGHBOURS, self_loop=self_loop, order=grouping)
            outs = []
            for s, mod in enumerate(modules):
                idx, val = bq.index[s], bq.valid[s]
                rel = pos[idx] - ctr[:, None, :]
                if feat is None:
                    msg = rel
                elif message_order == "features_first":
                    msg = torch.cat([feat[idx], rel], -1)
                else:
                    msg = torch.cat([rel, feat[idx]], -1)
                m, kk, c = msg.shape
                h = run_mlp(mod.conv.local_nn, msg.reshape(m * kk, c)).reshape(m, kk, -1)
                h = h.masked_fill(~val[..., None], float("-inf"))
                outs.append(h.amax(1))
            skips.append((pos, feat))
            pos, feat = ctr, torch.cat(outs, -1)
        # set_abstract_final is computed by the package's forward but its output is never used.
        skips.append((pos, feat))
        # Feature propagation: level-3 → level-3 (identity), → level-2, → level-1.
        x_pos, x = skips[3]
        for step, fp in enumerate(self.feat_prop):
            y_pos, y_skip = skips[3 - step]
            interp = knn_interpolate(x, x_pos, y_pos, 3)
            x = run_mlp(fp.nn, torch.cat([interp, y_skip], -1))
            x_pos = y_pos
        l1_pos = skips[1][0]
        head_in = torch.cat([l1_pos, x], -1).T[None]  # (1, 131, M): xyz first
        outs = [head(head_in)[0].T for head in self.multihead]
        return RawPrediction(l1_pos, outs[0][:, 0], outs[1], outs[2], outs[3][:, 0], fps)


def _bn_affine(bn: nn.BatchNorm1d) -> tuple[torch.Tensor, torch.Tensor]:
    """(scale, shift) of an eval-mode BatchNorm: y = scale·x + shift."""
    s = bn.weight / torch.sqrt(bn.running_var + bn.eps)
    return s, bn.bias - bn.running_mean * s


def _flush(t: torch.Tensor) -> torch.Tensor:
    # Some running means are denormal (~5.6e-45); denormals slow CPU kernels and mean nothing.
    t = t.detach().clone().float()
    t[t.abs() < 1e-30] = 0.0
    return t.contiguous()


class _FoldedMLP:
    """An MLP of Linear → ReLU → BN blocks with each BN folded into the next Linear.

    ``layers`` holds (W, b) of the Linear maps (the first one unfolded); ``last_bn`` the final BN
    (scale, shift), left for the caller (it must come after the max-pool's sign trick or be
    applied directly). ``block_order="bn_relu"`` (Linear → BN → ReLU, the *wrong* order, kept to
    show that it matters) folds each BN into its own Linear and leaves an identity ``last_bn``.
    """

    def __init__(self, seq: nn.Sequential, block_order: str = "relu_bn"):
        self.layers: list[tuple[torch.Tensor, torch.Tensor]] = []
        prev = None
        for blk in seq:
            lin, _, bn = blk
            W, b = lin.weight.detach().double(), lin.bias.detach().double()
            s_bn, t_bn = (v.detach().double() for v in _bn_affine(bn))
            if block_order == "bn_relu":
                self.layers.append((W * s_bn[:, None], b * s_bn + t_bn))
                prev = (torch.ones_like(s_bn), torch.zeros_like(t_bn))
                continue
            if prev is not None:
                s, t = prev
                b = b + W @ t
                W = W * s[None, :]
            self.layers.append((W, b))
            prev = (s_bn, t_bn)
        self.last_bn = prev

    def finalize(self, device) -> None:
        self.layers = [(_flush(W).to(device), _flush(b).to(device)) for W, b in self.layers]
        self.last_bn = tuple(_flush(v).to(device) for v in self.last_bn)


class FastContactGraspNet:
    """Inference-only, fused evaluation of a loaded :class:`ContactGraspNetModel` (see module doc).

    Args:
        model: the loaded model (eval mode); its weights are copied and folded.
        device: torch device to run on.
        message_order, block_order: the trained conventions by default; ``xyz_first`` /
            ``bn_relu`` build the wrong variants (only to show in tests that the order matters).
    """

    def __init__(self, model: ContactGraspNetModel, device: str | torch.device = "cpu",
                 message_order: str = "features_first", block_order: str = "relu_bn"):
        if message_order not in ("features_first", "xyz_first") or block_order not in ("relu_bn", "bn_relu"):
            raise ValueError(f"unknown message_order {message_order!r} or block_order {block_order!r}")
        self.device = torch.device(device)
        #: messages per MLP chunk on the CPU (about 4 MB per 64-channel activation); one chunk on CUDA.
        self.chunk_rows = 16384 if self.device.type == "cpu" else 1 << 30
        self.sa: list[dict] = []
        with torch.no_grad():
            for level, modules in enumerate(model.set_abstract_msg):
                mlps = [_FoldedMLP(mod.conv.local_nn, block_order) for mod in modules]
                for m in mlps:
                    m.finalize("cpu")
                # First layers of the three scales, split into the feature and the Δxyz part.
                W1 = torch.cat([m.layers[0][0] for m in mlps], 0)  # (sum out, C + 3)
                b1 = torch.cat([m.layers[0][1] for m in mlps], 0)
                c_feat = W1.shape[1] - 3
                # The message is [features, Δxyz] (features first); xyz_first is the wrong variant.
                feat_cols = slice(0, c_feat) if message_order == "features_first" else slice(3, 3 + c_feat)
                xyz_cols = slice(c_feat, c_feat + 3) if message_order == "features_first" else slice(0, 3)
                entry = {
                    "W_feat": W1[:, feat_cols].T.contiguous().to(self.device),  # (C, O)
                    "W_xyz": W1[:, xyz_cols].T.contiguous().to(self.device),  # (3, O)
                    "b1": b1.to(self.device),
                    "splits": [m.layers[0][0].shape[0] for m in mlps],
                    "rest": [],
                }
                for m in mlps:
                    rest = [(W.T.contiguous().to(self.device), b.to(self.device)) for W, b in m.layers[1:]]
                    s, t = m.last_bn
                    # max_j BN(relu(z_j)) per channel: scale ≥ 0 → relu(max z); scale < 0 → relu(min z).
                    # Negating the last layer's rows of negative-scale channels turns both into a max.
                    sign = torch.where(s < 0, -1.0, 1.0)
                    W_last, b_last = rest[-1]
                    rest[-1] = ((W_last * sign[None, :]).contiguous(), b_last * sign)
                    entry["rest"].append(
                        {"layers": rest, "sign": sign.to(self.device), "s": s.to(self.device), "t": t.to(self.device)}
                    )
                self.sa.append(entry)
            self.fp = []
            for fp in model.feat_prop:
                f = _FoldedMLP(fp.nn, block_order)
                f.finalize(self.device)
                self.fp.append([(W.T.contiguous(), b) for W, b in f.layers] + [f.last_bn])
            # Heads: conv2(BN(conv1 x)) is affine (dropout is the identity in eval, no ReLU).
            Ws, bs = [], []
            for head in model.multihead:
                c1, bn, _, c2 = head
                s, t = (v.double() for v in _bn_affine(bn))
                W1, b1 = c1.weight[..., 0].double(), c1.bias.double()
                W2, b2 = c2.weight[..., 0].double(), c2.bias.double()
                Ws.append(W2 @ (s[:, None] * W1))
                bs.append(W2 @ (s * b1 + t) + b2)
            self.head_W = _flush(torch.cat(Ws, 0).T).to(self.device)  # (131, 8)
            self.head_b = _flush(torch.cat(bs, 0)).to(self.device)

    def _sa_level(self, level: int, pos: torch.Tensor, feat: torch.Tensor | None, ctr_idx: torch.Tensor,
                  grouping: str, self_loop: bool, tm: dict) -> tuple[torch.Tensor, torch.Tensor]:
        e = self.sa[level]
        ctr = pos[ctr_idx]
        t0 = time.perf_counter()
        bq = ball_query(pos, ctr, SA_RADII[level], SA_NEIGHBOURS, self_loop=self_loop, order=grouping)
        t1 = time.perf_counter()
        tm["grouping"] = tm.get("grouping", 0.0) + t1 - t0
        # First layer per source point and per centre (affine in [f_j, x_j - c_i]).
        a_src = pos @ e["W_xyz"]
        if feat is not None:
            a_src = a_src + feat @ e["W_feat"]
        a_ctr = ctr @ e["W_xyz"] - e["b1"]
        outs = []
        o0 = 0
        for s, (width, rest) in enumerate(zip(e["splits"], e["rest"])):
            idx = bq.index[s]
            m, kk = idx.shape
            a_s = a_src[:, o0 : o0 + width].contiguous()
            a_c = a_ctr[:, o0 : o0 + width]
            o0 += width
            layers = rest["layers"]
            z = torch.empty((m, layers[-1][0].shape[1]), device=self.device)
            # Centres in chunks of ~CHUNK_ROWS messages: the elementwise passes then stay in cache
            # (memory traffic, not arithmetic, dominates these small-K matmuls on a CPU).
            step = max(1, self.chunk_rows // kk)
            for c0 in range(0, m, step):
                c1 = min(m, c0 + step)
                h = a_s.index_select(0, idx[c0:c1].reshape(-1)).view(c1 - c0, kk, width)
                h = h.sub_(a_c[c0:c1, None, :]).relu_().view(-1, width)
                for W, b in layers[:-1]:
                    h = torch.addmm(b, h, W).relu_()
                W, b = layers[-1]
                torch.amax(torch.addmm(b, h, W).view(c1 - c0, kk, -1), 1, out=z[c0:c1])
            # Undo the sign flip, then relu and the last BN.
            outs.append(torch.relu(z * rest["sign"]) * rest["s"] + rest["t"])
        tm["mlps"] = tm.get("mlps", 0.0) + time.perf_counter() - t1
        return ctr, torch.cat(outs, -1)

    @torch.no_grad()
    def __call__(
        self,
        points: torch.Tensor,
        rng: np.random.Generator | None = None,
        fps_index: list[np.ndarray] | None = None,
        grouping: str = "index",
        self_loop: bool = True,
    ) -> RawPrediction:
        """Forward pass on a centred, shuffled cloud ``points`` (N, 3) float32 (N >= 2048).

        Returns:
            :class:`RawPrediction` with ``timings`` (sampling, grouping, mlps, propagation, heads).
        """
        tm: dict[str, float] = {}
        points = points.to(self.device, torch.float32)
        t0 = time.perf_counter()
        fps = _fps_levels(points, rng, fps_index)
        tm["sampling"] = time.perf_counter() - t0
        pos, feat = points, None
        levels = [(pos, None)]
        for level in range(3):
            pos, feat = self._sa_level(level, pos, feat, torch.as_tensor(fps[level], device=self.device),
                                       grouping, self_loop, tm)
            levels.append((pos, feat))
        t0 = time.perf_counter()
        # FP1 interpolates the level-3 points onto themselves: exactly the identity up to float
        # rounding (weight 1e16 on the point itself), so its input is [f3, f3].
        x_pos, x = levels[3]
        for step, layers in enumerate(self.fp):
            y_pos, y_skip = levels[3 - step]
            interp = x if step == 0 else knn_interpolate(x, x_pos, y_pos, 3)
            h = torch.cat([interp, y_skip], -1)
            for W, b in layers[:-1]:
                h = torch.addmm(b, h, W).relu_()
            s, t = layers[-1]
            x = h * s + t
            x_pos = y_pos
        tm["propagation"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        l1_pos = levels[1][0]
        out = torch.addmm(self.head_b, torch.cat([l1_pos, x], -1), self.head_W)
        tm["heads"] = time.perf_counter() - t0
        return RawPrediction(l1_pos, out[:, 0], out[:, 1:4], out[:, 4:7], out[:, 7], fps, tm)


_MODELS: dict[tuple[str, str], tuple[ContactGraspNetModel, FastContactGraspNet]] = {}


_LOCK = threading.Lock()


def load_model(device: str = "cpu", path=None) -> tuple[ContactGraspNetModel, FastContactGraspNet]:
    """The checkpoint loaded with ``strict=True`` (every key and shape) plus its fused evaluator.

    Cached per (device, path) for the process. Raises :class:`~nvsgrasp.detect.weights.WeightsError`
    (one line, says how to fetch) if the file is missing or corrupt.
    """
    from nvsgrasp.detect import weights

    key = (str(device), str(path))
    with _LOCK:
        if key not in _MODELS:
            sd = weights.load_state_dict(path)
            model = ContactGraspNetModel()
            model.load_state_dict(sd, strict=True)
            model.eval()
            _MODELS[key] = (model, FastContactGraspNet(model, device))
        return _MODELS[key]

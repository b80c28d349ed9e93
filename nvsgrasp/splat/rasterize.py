"""Pure-PyTorch differentiable Gaussian rasterizer, fast on a CPU (tiled, hand-written compositing backward).

The pipeline per view (conventions and constants with their sources: docs/splat.md, Rasterizer):

1. :func:`project_gaussians` (autograd): scene -> camera transform, EWA 2D covariance
   Σ₂ = J Σ_c Jᵀ + 0.3·I (Zwicker et al. 2002; x/z, y/z clamped to the frustum + 30 % as in gsplat),
   conic Σ₂⁻¹, opacity-aware support radius ceil(√(2 ln(255·o)) · √λmax) (gsplat's rule without the
   3.33 cap: exactly the pixels with α ≥ 1/255 lie inside it), culling behind ``near`` and off-image.
2. Tile binning: each Gaussian is listed in every ``tile`` × ``tile`` block its support box touches;
   lists are ordered front to back by the camera z of the Gaussian centre (one global sort).
3. Compositing (:class:`_Composite`, a ``torch.autograd.Function``): tiles are grouped into chunks
   padded to the chunk's longest list; per chunk log α is one small GEMM of a 6-term polynomial basis
   in tile-centred pixel coordinates with per-(tile, Gaussian) coefficients (computed as log₂ α, α = exp2); α = min(0.99, o·e^{-σ}),
   α < 1/255 skipped; T = cumprod(1 − α); a pixel stops before the Gaussian that would take T to
   1e-4 or below (Inria's early stop); weights w = α·T_before; output = w @ [r, g, b, z, 1]. Each chunk
   runs in blocks of 32 list entries with T carried across; tiles whose pixels have all stopped leave
   between blocks (per-tile early stop), in forward and backward. The backward
   uses dL/dlog α_k = s_k − α_k/(1−α_k)·Σ_{j>k} s_j with s = w·dL/dw, so only w and α/(1−α) per block
   and each chunk's gathered (mx, my, a, b, c, log o, features) table are saved — for at most
   ``max_saved_elements`` composited elements; the backward composites the other chunks again.
   As in the Inria rasterizer the 0.99 clamp is not differentiated.

Outputs per pixel: colour Σ wᵢcᵢ (black background), depth Σ wᵢzᵢ (un-normalised, as SplaTAM),
alpha Σ wᵢ = 1 − T_final (the silhouette).

Pixel convention: pixel (row i, column j) is sampled at image coordinates (x = j, y = i), the same
convention as :func:`nvsgrasp.geometry.backproject` (GraspNet: u = fx·X/Z + cx with integer u).

Performance notes (the reasons and the measurements: docs/splat.md, Rasterizer): exponents are
floored at −30 before ``exp`` (float32 underflow takes a much slower path), chunks stay small (large
temporaries page-fault on every use; chunks of 512 k elements stay in cache), and the cumulative
products run along a dimension of 64 contiguous pixels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from nvsgrasp.splat.raster_types import (
    ALPHA_MAX,
    ALPHA_MIN,
    CLAMP_FOV,
    EPS2D,
    T_STOP,
    Gaussians,
    Projected,
    RasterCamera,
    RasterOutput,
)

_LOG_ALPHA_FLOOR = -30.0  # exp below about -87 takes float32's slow denormal path; -30 is far under 1/255
_LOG_ALPHA_FLOOR_F64 = -200.0  # the same floor for float64 (its underflow starts near -708)


def quat_to_rotmat(quats: torch.Tensor) -> torch.Tensor:
    """Rotation matrices of (N, 4) quaternions (w, x, y, z), normalised first; returns (N, 3, 3)."""
    q = quats / quats.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(-1, 3, 3)


def project_gaussians(gaussians: Gaussians, camera: RasterCamera) -> Projected:
    """EWA-project Gaussians into one camera and cull the invisible ones (docs/splat.md, Rasterizer).

    Gaussians with camera z below ``camera.near`` are culled, and so are those whose support
    (α ≥ 1/255) misses the image. ``quats`` are unused when ``log_scales`` is (N, 1) (isotropic).

    Returns:
        The visible Gaussians' :class:`Projected` quantities, sorted front to back.
    """
    means, width, height = gaussians.means, camera.width, camera.height
    R = camera.T_cam_scene[:3, :3].to(device=means.device, dtype=means.dtype)
    t = camera.T_cam_scene[:3, 3].to(device=means.device, dtype=means.dtype)
    K = camera.K
    fx, fy, cx, cy = (float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
    with torch.no_grad():
        z_all = means.detach() @ R[2] + t[2]
        keep = torch.nonzero(z_all > camera.near).squeeze(1)
    everyone = keep.numel() == means.shape[0]  # the usual case: no gather (and no scatter in backward)

    def kept(x: torch.Tensor) -> torch.Tensor:
        return x if everyone else x[keep]

    pc = kept(means) @ R.T + t
    x, y, z = pc.unbind(-1)
    inv_z = 1.0 / z
    tan_x, tan_y = 0.5 * width / fx, 0.5 * height / fy
    # Clamp the Jacobian's x/z like gsplat (asymmetric frustum + 30 %), with our pixel-centre convention.
    lo_x, hi_x = -(cx + 0.5) / fx - (CLAMP_FOV - 1) * tan_x, (width - 0.5 - cx) / fx + (CLAMP_FOV - 1) * tan_x
    lo_y, hi_y = -(cy + 0.5) / fy - (CLAMP_FOV - 1) * tan_y, (height - 0.5 - cy) / fy + (CLAMP_FOV - 1) * tan_y
    ux = (x * inv_z).clamp(lo_x, hi_x)
    uy = (y * inv_z).clamp(lo_y, hi_y)
    # J = [[fx/z, 0, -fx·ux/z], [0, fy/z, -fy·uy/z]]
    J = (fx * inv_z, -fx * ux * inv_z, fy * inv_z, -fy * uy * inv_z)
    ls = kept(gaussians.log_scales)
    quats = gaussians.quats if ls.shape[1] == 1 else kept(gaussians.quats)  # unused when isotropic
    sxx, sxy, syy = _covariance_2d(ls, quats, R, J)
    det = sxx * syy - sxy * sxy
    mx = fx * x * inv_z + cx
    my = fy * y * inv_z + cy
    opac = torch.sigmoid(kept(gaussians.opacity_logits))
    with torch.no_grad():
        mid = 0.5 * (sxx + syy)
        lam = mid + torch.sqrt(torch.clamp(mid * mid - det, min=0.1))
        ext = torch.sqrt(2.0 * torch.log(torch.clamp(opac * 255.0, min=1.0)))
        rad = torch.ceil(ext * torch.sqrt(lam))
        vis = (
            (det > 0)
            & (opac > ALPHA_MIN)
            & (mx + rad >= -0.5)
            & (mx - rad <= width - 0.5)
            & (my + rad >= -0.5)
            & (my - rad <= height - 0.5)
        )
        sel = torch.nonzero(vis).squeeze(1)
        order = torch.argsort(z.detach()[sel], stable=True)
        sel = sel[order]
    det_s = det[sel]
    conic = torch.stack([syy[sel] / det_s, -sxy[sel] / det_s, sxx[sel] / det_s], dim=-1)
    return Projected(
        index=keep[sel],
        mean2d=torch.stack([mx[sel], my[sel]], dim=-1),
        conic=conic,
        cov2d=torch.stack([sxx[sel], sxy[sel], syy[sel]], dim=-1),
        opacity=opac[sel],
        depth=z[sel],
        radius=rad[sel].long(),
    )


def _covariance_2d(ls: torch.Tensor, quats: torch.Tensor, R: torch.Tensor,
                   J: tuple[torch.Tensor, ...]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(Σxx, Σxy, Σyy) of Σ₂ = J Σ_c Jᵀ + 0.3·I for log-scales ``ls`` (isotropic when (P, 1)), with the
    Jacobian's nonzero entries ``J = (j00, j02, j11, j12)`` per Gaussian and the camera rotation ``R``."""
    j00, j02, j11, j12 = J
    if ls.shape[1] == 1:
        s2 = torch.exp(2.0 * ls[:, 0])
        # Σ_c = s² I (rotation invariant): Σ₂ = s² J Jᵀ
        sxx = s2 * (j00 * j00 + j02 * j02)
        sxy = s2 * (j02 * j12)
        syy = s2 * (j11 * j11 + j12 * j12)
    else:
        Rq = quat_to_rotmat(quats)
        M = R @ Rq * torch.exp(ls)[:, None, :]  # camera-frame R_cam·R_q·diag(s), (P, 3, 3)
        Sc = M @ M.transpose(1, 2)
        # rows of J: (j00, 0, j02) and (0, j11, j12)
        a0 = j00[:, None] * Sc[:, 0, :] + j02[:, None] * Sc[:, 2, :]  # J[0] Σ_c
        a1 = j11[:, None] * Sc[:, 1, :] + j12[:, None] * Sc[:, 2, :]  # J[1] Σ_c
        sxx = a0[:, 0] * j00 + a0[:, 2] * j02
        sxy = a0[:, 1] * j11 + a0[:, 2] * j12
        syy = a1[:, 1] * j11 + a1[:, 2] * j12
    return sxx + EPS2D, sxy, syy + EPS2D


@dataclass
class _Plan:
    """Tile lists of one view, chunked for padded dense compositing (no gradients)."""

    tile: int
    tiles_x: int
    tiles_y: int
    chunks: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]  # (tile ids (B,), padded lists (B, K), pad = P; counts (B,))
    pairs: int  # tile-Gaussian pairs
    elements: int  # padded dense elements over all chunks (pixels × list entries); after compositing, those composited
    block: int = 32  # list entries composited per step (tiles whose pixels have all stopped leave between steps)


def _plan_tiles(mean2d: torch.Tensor, radius: torch.Tensor, width: int, height: int, tile: int,
                chunk_elements: int, block: int = 32) -> _Plan:
    P = mean2d.shape[0]
    tiles_x, tiles_y = -(-width // tile), -(-height // tile)
    if P == 0:
        return _Plan(tile, tiles_x, tiles_y, [], 0, 0)
    m = mean2d.detach()
    r = radius.to(m.dtype)
    tx0 = torch.floor((m[:, 0] - r + 0.5) / tile).clamp(0, tiles_x - 1).long()
    tx1 = torch.floor((m[:, 0] + r + 0.5) / tile).clamp(0, tiles_x - 1).long()
    ty0 = torch.floor((m[:, 1] - r + 0.5) / tile).clamp(0, tiles_y - 1).long()
    ty1 = torch.floor((m[:, 1] + r + 0.5) / tile).clamp(0, tiles_y - 1).long()
    nx, ny = tx1 - tx0 + 1, ty1 - ty0 + 1
    mx, my, r2 = m[:, 0], m[:, 1], r * r

    # A tile whose pixel-centre rectangle is farther than r from the centre holds no pixel with
    # α ≥ 1/255 (that region lies within radius r), so it is left out of the Gaussian's tiles.

    # Gaussians whose box spans at most S × S tiles (nearly all): a dense (P, S, S) grid of candidate
    # tiles, no gathers. The circle test is separable: squared distances to S tile columns and S tile
    # rows, summed. Sort keys tile·P + Gaussian (unique), so one sort orders by tile, then depth;
    # candidates that miss get a sentinel key that sorts last, so no masked select is needed.
    S = 3
    small = (nx <= S) & (ny <= S)
    o = torch.arange(S, device=m.device)

    def gap2(t0: torch.Tensor, c: torch.Tensor, n: torch.Tensor) -> torch.Tensor:
        # (P, S) squared distance from c to the pixel-centre span of tiles t0 + o; inf past the box.
        lo = (t0[:, None] + o).to(m.dtype) * tile
        d = torch.clamp(torch.maximum(lo - c[:, None], c[:, None] - (lo + (tile - 1))), min=0)
        return torch.where(o < n[:, None], d * d, torch.full_like(d, math.inf))

    hit = (gap2(ty0, my, ny)[:, :, None] + gap2(tx0, mx, nx)[:, None, :] <= r2[:, None, None]) & small[:, None, None]
    narrow = tiles_x * tiles_y * P < 2**31 - 1  # int32 keys: the sort is about 2× faster
    itype = torch.int32 if narrow else torch.int64
    sentinel = torch.iinfo(itype).max
    base = (ty0 * tiles_x + tx0).to(itype) * P + torch.arange(P, dtype=itype, device=m.device)
    step = ((o[:, None] * tiles_x + o[None, :]).reshape(-1) * P).to(itype)
    cand = torch.where(hit.reshape(P, S * S), base[:, None] + step, torch.full((), sentinel, dtype=itype, device=m.device))
    keys = [cand.reshape(-1)]
    total = int(hit.sum())
    big = torch.nonzero(~small).squeeze(1)
    if big.numel():
        cnt = nx[big] * ny[big]
        n_big = int(cnt.sum())
        gid = torch.repeat_interleave(big, cnt)
        start = torch.cumsum(cnt, 0) - cnt
        local = torch.arange(n_big, device=m.device) - torch.repeat_interleave(start, cnt)
        nxg = nx[gid]
        txi = tx0[gid] + local % nxg
        tyi = ty0[gid] + local // nxg
        ddx = torch.clamp(torch.maximum(txi * tile - mx[gid], mx[gid] - (txi * tile + tile - 1)), min=0)
        ddy = torch.clamp(torch.maximum(tyi * tile - my[gid], my[gid] - (tyi * tile + tile - 1)), min=0)
        ok = ddx * ddx + ddy * ddy <= r2[gid]
        keys.append(((tyi * tiles_x + txi) * P + gid)[ok].to(itype))
        total += int(ok.sum())
    key = torch.cat(keys) if len(keys) > 1 else keys[0]
    key = torch.sort(key).values[:total].long()
    if total == 0:
        return _Plan(tile, tiles_x, tiles_y, [], 0, 0, block)
    tid = torch.div(key, P, rounding_mode="floor")
    gid = key - tid * P
    n_tiles = tiles_x * tiles_y
    counts = torch.bincount(tid, minlength=n_tiles)
    tstart = torch.cumsum(counts, 0) - counts
    order = torch.argsort(counts, descending=True, stable=True)
    counts_sorted = counts[order].tolist()
    px = tile * tile
    chunks = []
    elements = 0
    i = 0
    while i < n_tiles and counts_sorted[i] > 0:
        k = counts_sorted[i]
        b = max(1, min(n_tiles - i, chunk_elements // (min(k, block) * px)))
        tiles = order[i : i + b]
        c = counts[tiles]
        nz = int((c > 0).sum())
        tiles, c = tiles[:nz], c[:nz]
        col = torch.arange(k, device=m.device)
        valid = col[None, :] < c[:, None]
        idx = tstart[tiles][:, None] + col[None, :]
        lists = torch.where(valid, gid[idx.clamp(max=total - 1)], torch.full_like(idx, P))
        chunks.append((tiles, lists, c))
        elements += nz * k * px
        i += b
    return _Plan(tile, tiles_x, tiles_y, chunks, total, elements, block)


def _tile_basis(tile: int, dtype: torch.dtype, device: torch.device | str = "cpu") -> tuple[torch.Tensor, torch.Tensor]:
    """(6, tile²) basis [1, x, y, x², xy, y²] of tile-centred pixel coordinates, and the pixel offsets (tile², 2)."""
    o = torch.arange(tile, dtype=torch.float64) - 0.5 * (tile - 1)
    yy, xx = torch.meshgrid(o, o, indexing="ij")
    x, y = xx.reshape(-1), yy.reshape(-1)
    basis = torch.stack([torch.ones_like(x), x, y, x * x, x * y, y * y])
    return basis.to(dtype=dtype, device=device), torch.stack([x, y], dim=1).to(device)


def _coefficients(tab: torch.Tensor, tiles: torch.Tensor, tiles_x: int, tile: int):
    """Per-(tile, Gaussian) polynomial coefficients of log α.

    Args:
        tab: (B, K, 6) gathered (mx, my, a, b, c, log o) per list entry, global pixel coordinates.
        tiles: (B,) tile ids.

    Returns:
        coef (B, 6, K) for the basis [1, x, y, x², xy, y²] and the tile-centred centres mx, my (B, K).
    """
    half = 0.5 * (tile - 1)
    tcx = (tiles % tiles_x).to(tab.dtype) * tile + half
    tcy = (tiles // tiles_x).to(tab.dtype) * tile + half
    mx = tab[..., 0] - tcx[:, None]
    my = tab[..., 1] - tcy[:, None]
    a, b, c, lo = tab[..., 2], tab[..., 3], tab[..., 4], tab[..., 5]
    c1 = a * mx + b * my
    c2 = b * mx + c * my
    c0 = lo - 0.5 * (mx * c1 + my * c2)
    coef = torch.stack([c0, c1, c2, -0.5 * a, -b, -0.5 * c], dim=1)
    return coef, mx, my


class _ChunkCompositor:
    """The forward compositing of one chunk of tiles, callable again from the backward.

    The backward needs each block's weights w and α/(1−α): about 10 bytes per composited (pixel,
    Gaussian) element. The forward keeps them for at most ``max_saved_elements`` elements; the
    backward recomputes the remaining chunks with this same code (so the numbers are identical).
    """

    def __init__(self, table: torch.Tensor, plan: _Plan) -> None:
        self.table, self.plan = table, plan
        dtype = table.dtype
        basis, _ = _tile_basis(plan.tile, dtype, table.device)
        # The GEMM gives log₂ α (basis scaled by 1/ln 2): float32 exp2 runs about 3× faster than exp on
        # this CPU (Sleef), and α = 2^(log α / ln 2) is the same number to a few ulp.
        self.basis_t = (basis.T / math.log(2.0)).contiguous()  # (px, 6)
        self.log2_amax = math.log2(ALPHA_MAX)
        self.log2_amin = math.log2(ALPHA_MIN)
        self.floor2 = (_LOG_ALPHA_FLOOR if dtype != torch.float64 else _LOG_ALPHA_FLOOR_F64) / math.log(2.0)
        # α = o·e^{-σ} ≤ o, so the 0.99 clamp can only bind when some opacity reaches it.
        self.clamp_max = table.shape[0] > 1 and float(table[:-1, 5].max()) >= math.log(ALPHA_MAX) - 1e-6

    def run(self, tiles: torch.Tensor, lists: torch.Tensor, cnt: torch.Tensor, keep_blocks: bool):
        """Composite one chunk: (acc (B, C, px), gathered table, blocks for the backward or [], elements)."""
        plan, table = self.plan, self.table
        tile, kb = plan.tile, plan.block
        px = tile * tile
        B, Kc = lists.shape
        D = table.shape[1]
        tab = table.index_select(0, lists.reshape(-1)).reshape(B, Kc, D)
        coef_all, _, _ = _coefficients(tab[..., :6], tiles, plan.tiles_x, tile)  # (B, 6, K)
        acc = None
        carry = None
        alive = None  # None: every tile of the chunk
        blocks = []
        done = 0
        for k0 in range(0, Kc, kb):
            k1 = min(k0 + kb, Kc)
            if carry is not None:
                # Per-tile early stop: a tile leaves once every pixel has stopped (carried T = 0)
                # or its list is used up; later blocks only composite the live tiles.
                ids = torch.arange(B, device=lists.device) if alive is None else alive
                keep = (carry.amax(dim=1) > 0) & (cnt[ids] > k0)
                if not bool(keep.all()):
                    sel = torch.nonzero(keep).squeeze(1)
                    if sel.numel() == 0:
                        break
                    alive = ids[sel]
                    carry = carry[sel]
            if alive is None:
                coef = coef_all[:, :, k0:k1]
                f_blk = tab[:, k0:k1, 6:]
            else:
                coef = coef_all[alive, :, k0:k1]
                f_blk = tab[alive, k0:k1, 6:]
            Bb = coef.shape[0]
            la = torch.bmm(self.basis_t.expand(Bb, px, 6), coef)  # (Bb, px, kb) log₂ α before clamps
            # α < 1/255 is skipped: such exponents go to the floor (α ≈ 1e-13, which changes no T in
            # float32) in the same pass that keeps exp off its slow underflow path.
            torch.threshold_(la, self.log2_amin, self.floor2)
            if self.clamp_max:
                la.clamp_(max=self.log2_amax)
            alpha = la.exp2_()
            onem = torch.sub(1.0, alpha)
            q = alpha.div_(onem)  # α/(1−α) ≤ 99; also what the backward needs
            if carry is not None:
                onem[:, :, 0].mul_(carry)  # T carried in from the previous block
            T = torch.cumprod(onem, dim=2)
            del onem
            # Early stop: the Gaussian that would take T to T_STOP or below, and all behind it, get no
            # weight. Zeroing those T and using w = α/(1−α)·T_incl (= α·T_excl where kept) needs no mask.
            torch.threshold_(T, T_STOP, 0.0)
            carry = T[:, :, -1].clone()
            w = T.mul_(q)
            del T
            part = torch.bmm(f_blk.transpose(1, 2), w.transpose(1, 2))  # (Bb, C, px)
            if acc is None:
                acc = part
            elif alive is None:
                acc.add_(part)
            else:
                acc.index_add_(0, alive, part)
            done += Bb * px * (k1 - k0)
            if keep_blocks:
                # q of dropped pairs is not zeroed: their s and suffix terms are zero, so it never counts.
                blocks.append((alive, k0, k1, w, q, f_blk))
        return acc, tab, blocks, done


class _Composite(torch.autograd.Function):
    """Front-to-back compositing over the tile plan with a hand-written backward.

    Inputs are the per-Gaussian table (P, 6) = (mx, my, a, b, c, log o) and features (P, C); the
    output is the (H, W, C) image Σ wᵢ fᵢ. Per chunk the dense arrays are laid out (tiles, pixels, K)
    so that the scans along K run over contiguous memory (2× faster than along a strided dimension).
    """

    @staticmethod
    def forward(ctx, geom, feats, plan: _Plan, height: int, width: int, max_saved_elements: int | None = None):
        C = feats.shape[1]
        px = plan.tile * plan.tile
        # One padding row (index P): log-opacity -100 (clamped to the floor, so α = 0), features 0.
        pad = geom.new_zeros(1, 6)
        pad[0, 5] = -100.0
        table = torch.cat([torch.cat([geom, pad]), torch.cat([feats, feats.new_zeros(1, C)])], dim=1)
        n_tiles = plan.tiles_x * plan.tiles_y
        out_tiles = feats.new_zeros(n_tiles, C, px)
        need_grad = ctx.needs_input_grad[0] or ctx.needs_input_grad[1]
        comp = _ChunkCompositor(table, plan)
        saved: list = []  # per chunk: (tab, blocks) kept for the backward, or None (recomputed there)
        budget = math.inf if max_saved_elements is None else max_saved_elements
        done = 0
        for tiles, lists, cnt in plan.chunks:
            keep = need_grad and budget > 0
            acc, tab, blocks, n = comp.run(tiles, lists, cnt, keep_blocks=keep)
            out_tiles[tiles] = acc
            done += n
            if need_grad:
                saved.append((tab, blocks) if keep else None)
                budget -= n if keep else 0
        plan.elements = done
        ctx.plan = plan
        ctx.saved_chunks = saved
        ctx.save_for_backward(table)
        return _untile(out_tiles, plan, height, width)

    @staticmethod
    def backward(ctx, grad_img):
        (table,) = ctx.saved_tensors
        plan = ctx.plan
        tile = plan.tile
        dtype = table.dtype
        D = table.shape[1]
        px = tile * tile
        basis, _ = _tile_basis(tile, dtype, table.device)
        g_tiles = _tile(grad_img, plan)  # (n_tiles, C, px)
        # Gradients are accumulated column-major, (D, P + 1): index_add_ along dim 1 adds D contiguous
        # vectors, about 4× faster on a CPU than adding P-row slices of D values along dim 0.
        d_table = table.new_zeros(D, table.shape[0])
        # q of a pair clamped at ALPHA_MAX (the clamp value rounded in this dtype); such pairs get no α gradient.
        amax = torch.tensor(math.log(ALPHA_MAX), dtype=dtype).exp()
        qmax = float(amax / (1 - amax)) * (1 - 1e-6)
        log_omax = math.log(ALPHA_MAX) - 1e-6
        half = 0.5 * (tile - 1)
        comp = None
        for i, ((tiles, lists, cnt), kept) in enumerate(zip(plan.chunks, ctx.saved_chunks)):
            ctx.saved_chunks[i] = None  # freed as soon as its gradients are added
            if kept is None:  # over the forward's memory budget: composite this chunk again
                comp = comp or _ChunkCompositor(table, plan)
                _, tab_f, blocks, _ = comp.run(tiles, lists, cnt, keep_blocks=True)
            else:
                tab_f, blocks = kept
            if not blocks:
                continue
            # Entries behind the chunk's last composited block have no gradient: leave them out.
            B, Kc = lists.shape[0], blocks[-1][2]
            flat = lists[:, :Kc].reshape(-1)
            geo = tab_f[:, :Kc, :6]  # the forward's gathered (mx, my, a, b, c, log o)
            g_all = g_tiles[tiles]  # (B, C, px)
            clamp_possible = float(geo[..., 5].max()) >= log_omax
            # d_tab[i]: dL/d(column i of the table) per list entry, (D, B, Kc); features filled per block.
            d_tab = geo.new_empty(D, B, Kc)
            d_tab[6:].zero_()
            dcoef = geo.new_zeros(B, 6, Kc)
            later = None  # (B, px) Σ s over the blocks already done (those behind)
            for alive, k0, k1, w, q, f_blk in reversed(blocks):
                g = g_all if alive is None else g_all[alive]
                df = torch.bmm(g, w)  # (Bb, C, kb)
                s = torch.bmm(g.transpose(1, 2), f_blk.transpose(1, 2))  # dL/dw (Bb, px, kb)
                s.mul_(w)
                suffix = torch.cumsum(s, dim=2)
                tot = suffix[:, :, -1].clone()
                if later is None:
                    tail = tot
                    later = geo.new_zeros(B, px)
                else:
                    tail = tot + (later if alive is None else later[alive])
                torch.sub(tail[:, :, None], suffix, out=suffix)  # Σ_{j>k} s_j
                if alive is None:
                    later.add_(tot)
                else:
                    later.index_add_(0, alive, tot)
                s.addcmul_(q, suffix, value=-1.0)  # dL/dlog α = s − q·suffix
                del suffix
                # The 0.99 clamp is not differentiated (Inria convention); only opacities ≥ 0.99 can reach it.
                if clamp_possible:
                    s.masked_fill_(q >= qmax, 0.0)
                dc = torch.matmul(basis, s)  # (Bb, 6, kb)
                del s
                if alive is None:
                    dcoef[:, :, k0:k1] = dc
                    d_tab[6:, :, k0:k1] = df.transpose(0, 1)
                else:
                    dcoef[alive, :, k0:k1] = dc
                    d_tab[6:, alive, k0:k1] = df.transpose(0, 1)
            # Chain rule of _coefficients: dL/dcoef -> dL/d(mx, my, a, b, c, log o), tile-centred mx, my.
            mx = geo[..., 0] - ((tiles % plan.tiles_x).to(dtype) * tile + half)[:, None]
            my = geo[..., 1] - ((tiles // plan.tiles_x).to(dtype) * tile + half)[:, None]
            a, b, c = geo[..., 2], geo[..., 3], geo[..., 4]
            g0, g1, g2, g3, g4, g5 = dcoef.unbind(1)
            c1 = torch.mul(a, mx).addcmul_(b, my)
            c2 = torch.mul(b, mx).addcmul_(c, my)
            g0x, g0y = g0 * mx, g0 * my
            torch.mul(g1, a, out=d_tab[0]).addcmul_(g2, b).addcmul_(g0, c1, value=-1.0)  # d mx
            torch.mul(g1, b, out=d_tab[1]).addcmul_(g2, c).addcmul_(g0, c2, value=-1.0)  # d my
            torch.mul(g1, mx, out=d_tab[2]).add_(g3, alpha=-0.5).addcmul_(g0x, mx, value=-0.5)  # d a
            torch.mul(g1, my, out=d_tab[3]).addcmul_(g2, mx).sub_(g4).addcmul_(g0x, my, value=-1.0)  # d b
            torch.mul(g2, my, out=d_tab[4]).add_(g5, alpha=-0.5).addcmul_(g0y, my, value=-0.5)  # d c
            d_tab[5].copy_(g0)  # d log o
            d_table.index_add_(1, flat, d_tab.view(D, -1))
            del tab_f, blocks
        ctx.saved_chunks = None
        return d_table[:6, :-1].T, d_table[6:, :-1].T, None, None, None, None


def _untile(out_tiles: torch.Tensor, plan: _Plan, height: int, width: int) -> torch.Tensor:
    """(n_tiles, C, t²) tile outputs -> (H, W, C) image."""
    t, C = plan.tile, out_tiles.shape[1]
    img = out_tiles.reshape(plan.tiles_y, plan.tiles_x, C, t, t).permute(0, 3, 1, 4, 2)
    return img.reshape(plan.tiles_y * t, plan.tiles_x * t, C)[:height, :width]


def _tile(img: torch.Tensor, plan: _Plan) -> torch.Tensor:
    """(H, W, C) image -> (n_tiles, C, t²), zero-padded to whole tiles."""
    t = plan.tile
    H, W, C = img.shape
    full = img.new_zeros(plan.tiles_y * t, plan.tiles_x * t, C)
    full[:H, :W] = img
    return full.reshape(plan.tiles_y, t, plan.tiles_x, t, C).permute(0, 2, 4, 1, 3).reshape(-1, C, t * t)


def rasterize(
    gaussians: Gaussians,
    camera: RasterCamera,
    tile: int = 8,
    chunk_elements: int = 1 << 19,
    max_saved_elements: int | None = None,
) -> RasterOutput:
    """Render colour, accumulated depth and silhouette of one view; differentiable w.r.t. all Gaussian tensors.

    Args:
        gaussians: the splat's tensors. camera: the view.
        tile: tile edge, px (8 is the measured optimum for σ₂D ≈ 2 px; 4 for 1-px Gaussians).
        chunk_elements: padded dense elements per compositing chunk (bounds temporaries).
        max_saved_elements: composited elements whose weights the forward keeps for the backward
            (8 bytes each); chunks past it are composited again in the backward (same numbers, more
            time). None: keep all.

    Returns:
        :class:`RasterOutput`.
    """
    width, height = camera.width, camera.height
    proj = project_gaussians(gaussians, camera)
    plan = _plan_tiles(proj.mean2d, proj.radius, width, height, tile, chunk_elements)
    idx = proj.index
    feats = torch.cat([gaussians.colors[idx], proj.depth[:, None], torch.ones_like(proj.depth)[:, None]], dim=1)
    geom = torch.cat([proj.mean2d, proj.conic, torch.log(proj.opacity)[:, None]], dim=1)
    img = _Composite.apply(geom, feats, plan, height, width, max_saved_elements)
    return RasterOutput(img[..., :3], img[..., 3], img[..., 4], proj, plan.pairs, plan.elements)

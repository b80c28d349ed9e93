"""Compiled CPU rasterizer: gsplat's tile algorithm as numba kernels, with the inputs, rules and outputs of
:func:`nvsgrasp.splat.rasterize.rasterize`.

The pipeline per view (docs/splat.md, Compiled CPU rasterizer; the algorithm is gsplat's, Ye et al.,
"gsplat: An Open-Source Library for Gaussian Splatting", 2024, github.com/nerfstudio-project/gsplat,
itself the tile rasterizer of Kerbl et al., "3D Gaussian Splatting for Real-Time Radiance Field
Rendering", SIGGRAPH 2023, written anew for a CPU):

1. Projection (:class:`_Project`: :func:`_project_forward`, hand-written :func:`_project_backward`):
   the same EWA projection, opacity-aware support radius and culling as
   :func:`nvsgrasp.splat.rasterize.project_gaussians`, with the same operation order; the
   camera-frame centres are its torch matrix product, so camera z, hence the depth order, is the
   same. The visible Gaussians are ordered front to back by a stable radix sort of z
   (:func:`_visible_by_depth`, the order of ``torch.argsort(stable=True)``).
2. Tile binning (:func:`_bin_count`, :func:`_bin_fill`): the torch rasterizer's rule (support box,
   tiles the support circle misses dropped); a counting sort over the depth-sorted Gaussians writes
   each tile's list already in depth order, and each Gaussian's list of its (tile, entry) slots.
3. Forward (:func:`_composite_forward`, one tile per ``prange`` task, tiles dealt to the threads by
   :func:`_balanced_order`): per pixel front to back, α = min(ALPHA_MAX, o·exp(−σ)), α < ALPHA_MIN
   skipped, stop before the Gaussian that would take T to ≤ T_STOP; colour Σwc, depth Σwz, alpha Σw;
   each pixel's last contributor and final T are kept. The pixels are the SIMD lanes: one Gaussian at
   a time over the blocks of 16 pixels (2 rows of an 8-px tile) that its support box covers,
   branch-free; a block leaves when its pixels have all stopped, the tile when all have.
4. Backward (:func:`_composite_backward`): per pixel back to front from the last contributor,
   recovering T by division (gsplat's backward) and carrying Σ_{j>k} w_j g·f_j, so
   dL/dα_k = T_k g·f_k − (Σ_{j>k} w_j g·f_j)/(1 − α_k). Each (tile, list entry) gets its own row of
   gradients (mean2d, conic, opacity, the 5 features), written over its row of the pair table
   (:func:`_pair_table`, the Gaussians in list order, built by the forward when gradients are
   needed); :func:`_gather_pairs` then sums each Gaussian's rows in a fixed order: race-free and
   deterministic without atomics. As in the Inria rasterizer the 0.99 clamp is not differentiated.

Numerics: float32 throughout (float64 inputs are converted; images and gradients come back in the
input dtype). The exponent is evaluated in log₂ units and 2^x by :func:`_exp2_neg` (degree-6
polynomial, relative error ~2e-7, exact 2^k from its bits) on [−10, 0] only: below it α < 1/255 for
any opacity. No fast-math except ``reassoc`` in :func:`_sum_terms` (a per-pair sum over pixels);
forward and backward compute α with the same code, so their skip and stop decisions agree bit for
bit. Results do not depend on the thread count.

Threads: numba's thread count follows ``torch.get_num_threads()`` at every call. The kernels are
compiled on first use and cached on disk (numba ``cache=True``: ``__pycache__`` beside this file, or
numba's user cache directory when that is not writable).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numba
import numpy as np
import torch
from llvmlite import ir
from numba import njit, prange
from numba.core import types
from numba.extending import intrinsic

# numba's parallel loops run on a threading layer chosen at the first parallel launch, by default
# TBB first: with an older TBB in the process (open3d loads its own libtbb.so.12, interface version
# 12050 in open3d 0.20; numba needs 12060) it prints a NumbaWarning into the run's output and falls
# back to OpenMP. OpenMP first gives the same
# layer without the warning, and still falls back to TBB, then the workqueue (which is not safe for
# two threads launching kernels at once, as the threads runner's scenes do), where OpenMP is missing.
# A user's NUMBA_THREADING_LAYER or NUMBA_THREADING_LAYER_PRIORITY wins (numba reads them itself).
if not {"NUMBA_THREADING_LAYER", "NUMBA_THREADING_LAYER_PRIORITY"} & set(os.environ):
    numba.config.THREADING_LAYER_PRIORITY = ["omp", "tbb", "workqueue"]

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

# float32 constants: numba types a Python float literal as float64 and would promote every
# float32 expression it meets, so each constant the kernels use is a numpy float32 global.
_F = np.float32
_ZERO, _HALF, _ONE, _TWO = _F(0.0), _F(0.5), _F(1.0), _F(2.0)
_AMAX, _AMIN, _TSTOP, _EPS2D = _F(ALPHA_MAX), _F(ALPHA_MIN), _F(T_STOP), _F(EPS2D)
_X2_FLOOR = _F(-10.0)  # 2^-10 < 1/255: below it every α is skipped, so 2^x is only needed on [-10, 0]
_E1, _E2, _E3, _E4, _E5, _E6 = (_F(math.log(2) ** k / math.factorial(k)) for k in range(1, 7))  # 2^r = e^{r ln 2}
_RAD_FLOOR = _F(0.1)  # the projection's floor under λ's discriminant (as project_gaussians)
_N_FEATS = 5  # r, g, b, z, 1
_GRAD_COLS = 11  # per (tile, entry): d mx, d my, d a, d b, d c, d o, d r, d g, d b, d z, d 1
DEFAULT_TILE = 8
"""Tile edge, px: 8 pixels per row are one AVX2 float32 vector (measured: docs/splat.md)."""


@intrinsic
def _bits_to_f32(typingctx, bits):
    """The float32 whose IEEE-754 bits are the low 32 bits of the integer ``bits``."""
    if not isinstance(bits, types.Integer):
        return None

    def codegen(context, builder, signature, args):
        v = args[0]
        if v.type.width > 32:
            v = builder.trunc(v, ir.IntType(32))
        elif v.type.width < 32:
            v = builder.zext(v, ir.IntType(32))
        return builder.bitcast(v, ir.FloatType())

    return types.float32(bits), codegen


@njit(inline="always", cache=True, error_model="numpy")
def _exp2_neg(x):
    """2^x for float32 x in [−10, 0] (relative error ~2e-7), vectorisable (no libm call).

    x = k + r with k = round(x) (so x − k is exact) and |r| ≤ ½; 2^r is its degree-6 Taylor polynomial
    and 2^k is built from its IEEE-754 bits.
    """
    kf = np.floor(x + _HALF)
    r = x - kf
    r2 = r * r
    # Estrin's scheme: a shorter dependency chain than Horner's (the loops are latency-bound)
    p = ((_ONE + _E1 * r) + (_E2 + _E3 * r) * r2) + ((_E4 + _E5 * r) + _E6 * r2) * (r2 * r2)
    return p * _bits_to_f32((np.int32(kf) + 127) << 23)


@njit(inline="always", cache=True, error_model="numpy")
def _alpha(dx, dy, a2, b2, c2, o):
    """(o·e^{−σ}, α = min(ALPHA_MAX, o·e^{−σ})) at offset (dx, dy) from the centre.

    σ·log₂e = (a2·dx + b2·dy)·dx + c2·dy² with the Gaussian's (a2, b2, c2) = (½a, b, ½c)·log₂e
    (geometry table columns 2-4).
    """
    raw = o * _exp2_neg(max(-((a2 * dx + b2 * dy) * dx + c2 * dy * dy), _X2_FLOOR))
    return raw, min(raw, _AMAX)


# ---------------------------------------------------------------------------------------------
# Projection


@njit(inline="always", cache=True, error_model="numpy")
def _cov2d(i, pc, log_scales, quats, Rm, fx, fy, lo_x, hi_x, lo_y, hi_y):
    """EWA 2D covariance of kept Gaussian i, as project_gaussians computes it (same operation order).

    Returns inv_z, ux, uy, (j00, j02, j11, j12), (sxx, sxy, syy) before the low-pass, and the
    unclamped x/z, y/z.
    """
    x, y, z = pc[i, 0], pc[i, 1], pc[i, 2]
    inv_z = _ONE / z
    rx, ry = x * inv_z, y * inv_z
    ux = min(max(rx, lo_x), hi_x)
    uy = min(max(ry, lo_y), hi_y)
    j00, j02 = fx * inv_z, -fx * ux * inv_z
    j11, j12 = fy * inv_z, -fy * uy * inv_z
    if log_scales.shape[1] == 1:
        s2 = np.exp(_TWO * log_scales[i, 0])
        sxx = s2 * (j00 * j00 + j02 * j02)
        sxy = s2 * (j02 * j12)
        syy = s2 * (j11 * j11 + j12 * j12)
    else:
        Sc = _cov3d(i, log_scales, quats, Rm)
        a00 = j00 * Sc[0, 0] + j02 * Sc[2, 0]  # J[0] Σ_c
        a01 = j00 * Sc[0, 1] + j02 * Sc[2, 1]
        a02 = j00 * Sc[0, 2] + j02 * Sc[2, 2]
        a11 = j11 * Sc[1, 1] + j12 * Sc[2, 1]  # J[1] Σ_c
        a12 = j11 * Sc[1, 2] + j12 * Sc[2, 2]
        sxx = a00 * j00 + a02 * j02
        sxy = a01 * j11 + a02 * j12
        syy = a11 * j11 + a12 * j12
    return inv_z, ux, uy, rx, ry, j00, j02, j11, j12, sxx, sxy, syy


@njit(inline="always", cache=True, error_model="numpy")
def _unit_quat(i, quats):
    w, x, y, z = quats[i, 0], quats[i, 1], quats[i, 2], quats[i, 3]
    n = np.sqrt(w * w + x * x + y * y + z * z)
    inv = _ONE / max(n, _F(1e-12))
    return w * inv, x * inv, y * inv, z * inv, n


@njit(inline="always", cache=True, error_model="numpy")
def _rotmat(w, x, y, z):
    R = np.empty((3, 3), np.float32)
    R[0, 0] = _ONE - _TWO * (y * y + z * z)
    R[0, 1] = _TWO * (x * y - w * z)
    R[0, 2] = _TWO * (x * z + w * y)
    R[1, 0] = _TWO * (x * y + w * z)
    R[1, 1] = _ONE - _TWO * (x * x + z * z)
    R[1, 2] = _TWO * (y * z - w * x)
    R[2, 0] = _TWO * (x * z - w * y)
    R[2, 1] = _TWO * (y * z + w * x)
    R[2, 2] = _ONE - _TWO * (x * x + y * y)
    return R


@njit(inline="always", cache=True, error_model="numpy")
def _scaled_rot(i, log_scales, quats, Rm):
    """M = R_cam · R(q) · diag(s) (3, 3) and R_cam · R(q) of anisotropic Gaussian i."""
    w, x, y, z, _ = _unit_quat(i, quats)
    Rq = _rotmat(w, x, y, z)
    Rc = np.empty((3, 3), np.float32)
    M = np.empty((3, 3), np.float32)
    for r in range(3):
        for c in range(3):
            Rc[r, c] = Rm[r, 0] * Rq[0, c] + Rm[r, 1] * Rq[1, c] + Rm[r, 2] * Rq[2, c]
            M[r, c] = Rc[r, c] * np.exp(log_scales[i, c])
    return M, Rc


@njit(inline="always", cache=True, error_model="numpy")
def _cov3d(i, log_scales, quats, Rm):
    M, _ = _scaled_rot(i, log_scales, quats, Rm)
    Sc = np.empty((3, 3), np.float32)
    for r in range(3):
        for c in range(3):
            Sc[r, c] = M[r, 0] * M[c, 0] + M[r, 1] * M[c, 1] + M[r, 2] * M[c, 2]
    return Sc


@njit(parallel=True, cache=True, error_model="numpy")
def _project_forward(pc, log_scales, quats, logits, Rm, cam, width, height, out, radius, vis):
    """Screen-space quantities of every kept Gaussian (rows of ``pc``, camera frame).

    ``cam`` = (fx, fy, cx, cy, lo_x, hi_x, lo_y, hi_y) float32. Writes ``out`` (N, 9) = (mx, my, a, b,
    c, Σxx, Σxy, Σyy, o), ``radius`` (N,) int64 and ``vis`` (N,) bool.
    """
    fx, fy, cx, cy = cam[0], cam[1], cam[2], cam[3]
    lo_x, hi_x, lo_y, hi_y = cam[4], cam[5], cam[6], cam[7]
    wmax, hmax = _F(width) - _HALF, _F(height) - _HALF
    for i in prange(pc.shape[0]):
        inv_z, _, _, _, _, _, _, _, _, sxx, sxy, syy = _cov2d(i, pc, log_scales, quats, Rm, fx, fy,
                                                               lo_x, hi_x, lo_y, hi_y)
        sxx = sxx + _EPS2D
        syy = syy + _EPS2D
        det = sxx * syy - sxy * sxy
        mx = fx * pc[i, 0] * inv_z + cx
        my = fy * pc[i, 1] * inv_z + cy
        o = _ONE / (_ONE + np.exp(-logits[i]))
        mid = _HALF * (sxx + syy)
        lam = mid + np.sqrt(max(mid * mid - det, _RAD_FLOOR))
        ext = np.sqrt(_TWO * np.log(max(o * _F(255.0), _ONE)))
        rad = np.ceil(ext * np.sqrt(lam))
        vis[i] = ((det > _ZERO) and (o > _AMIN) and (mx + rad >= -_HALF) and (mx - rad <= wmax)
                  and (my + rad >= -_HALF) and (my - rad <= hmax))
        out[i, 0], out[i, 1] = mx, my
        out[i, 2], out[i, 3], out[i, 4] = syy / det, -sxy / det, sxx / det
        out[i, 5], out[i, 6], out[i, 7] = sxx, sxy, syy
        out[i, 8] = o
        radius[i] = np.int64(rad) if vis[i] else 0


@njit(cache=True, error_model="numpy")
def _visible_by_depth(vis, z):
    """Rows where ``vis``, ordered by ascending z > 0, ties by row (stable LSD radix sort on z's bits)."""
    n = 0
    for i in range(vis.shape[0]):
        n += vis[i]
    idx = np.empty(n, np.int64)
    key = np.empty(n, np.int64)
    j = 0
    bits = z.view(np.int32)  # z > 0: the IEEE bits order like the values
    for i in range(vis.shape[0]):
        if vis[i]:
            idx[j] = i
            key[j] = bits[i]
            j += 1
    idx2 = np.empty_like(idx)
    key2 = np.empty_like(key)
    for p in range(4):
        shift = 8 * p
        hist = np.zeros(257, np.int64)
        for i in range(n):
            hist[((key[i] >> shift) & 255) + 1] += 1
        if hist.max() == n:  # this byte is the same in every key
            continue
        for d in range(256):
            hist[d + 1] += hist[d]
        for i in range(n):
            d = (key[i] >> shift) & 255
            idx2[hist[d]] = idx[i]
            key2[hist[d]] = key[i]
            hist[d] += 1
        idx, idx2 = idx2, idx
        key, key2 = key2, key
    return idx


@njit(parallel=True, cache=True, error_model="numpy")
def _project_backward(rows, pc, log_scales, quats, logits, Rm, cam, g_out, g_depth, g_means, g_ls, g_quats, g_logits):
    """Chain rule of the projection for the visible Gaussians (kept rows ``rows``) into the kept rows' grads.

    ``g_out`` (P, 9): dL/d(mx, my, a, b, c, Σxx, Σxy, Σyy, o); ``g_depth`` (P,). Writes rows ``rows``
    of ``g_means`` (d means, scene frame), ``g_ls``, ``g_quats`` (anisotropic only), ``g_logits``.
    """
    fx, fy = cam[0], cam[1]
    lo_x, hi_x, lo_y, hi_y = cam[4], cam[5], cam[6], cam[7]
    aniso = log_scales.shape[1] == 3
    for v in prange(rows.shape[0]):
        i = rows[v]
        inv_z, ux, uy, rx, ry, j00, j02, j11, j12, sxx, sxy, syy = _cov2d(i, pc, log_scales, quats, Rm, fx, fy,
                                                                          lo_x, hi_x, lo_y, hi_y)
        sxx = sxx + _EPS2D
        syy = syy + _EPS2D
        det = sxx * syy - sxy * sxy
        ga, gb, gc = g_out[v, 2], g_out[v, 3], g_out[v, 4]
        inv_det = _ONE / det
        g_det = -(ga * syy - gb * sxy + gc * sxx) * inv_det * inv_det
        g_xx = gc * inv_det + g_det * syy + g_out[v, 5]
        g_yy = ga * inv_det + g_det * sxx + g_out[v, 7]
        g_xy = -gb * inv_det - _TWO * g_det * sxy + g_out[v, 6]
        # Σ₂ = J Σ_c Jᵀ; G = dL/dΣ₂ as a symmetric matrix [[g_xx, g_xy/2], [g_xy/2, g_yy]].
        h = _HALF * g_xy
        if not aniso:
            s2 = np.exp(_TWO * log_scales[i, 0])
            g_s2 = g_xx * (j00 * j00 + j02 * j02) + g_xy * (j02 * j12) + g_yy * (j11 * j11 + j12 * j12)
            g_ls[i, 0] = g_s2 * _TWO * s2
            # dL/dJ = 2 s² G J
            g_j00 = _TWO * s2 * g_xx * j00
            g_j02 = _TWO * s2 * (g_xx * j02 + h * j12)
            g_j11 = _TWO * s2 * g_yy * j11
            g_j12 = _TWO * s2 * (h * j02 + g_yy * j12)
        else:
            M, Rc = _scaled_rot(i, log_scales, quats, Rm)
            Sc = np.empty((3, 3), np.float32)
            for r in range(3):
                for c in range(3):
                    Sc[r, c] = M[r, 0] * M[c, 0] + M[r, 1] * M[c, 1] + M[r, 2] * M[c, 2]
            # J rows (j00, 0, j02), (0, j11, j12); GJ = G J (2, 3); V = Jᵀ G J = dL/dΣ_c (3, 3).
            gj0 = (g_xx * j00, h * j11, g_xx * j02 + h * j12)
            gj1 = (h * j00, g_yy * j11, h * j02 + g_yy * j12)
            V = np.empty((3, 3), np.float32)
            for c in range(3):
                V[0, c] = j00 * gj0[c]
                V[1, c] = j11 * gj1[c]
                V[2, c] = j02 * gj0[c] + j12 * gj1[c]
            # dL/dJ = 2 G J Σ_c, the four non-zero entries.
            g_j00 = _TWO * (gj0[0] * Sc[0, 0] + gj0[1] * Sc[1, 0] + gj0[2] * Sc[2, 0])
            g_j02 = _TWO * (gj0[0] * Sc[0, 2] + gj0[1] * Sc[1, 2] + gj0[2] * Sc[2, 2])
            g_j11 = _TWO * (gj1[0] * Sc[0, 1] + gj1[1] * Sc[1, 1] + gj1[2] * Sc[2, 1])
            g_j12 = _TWO * (gj1[0] * Sc[0, 2] + gj1[1] * Sc[1, 2] + gj1[2] * Sc[2, 2])
            # Σ_c = M Mᵀ: dL/dM = 2 V M; M = R_c diag(s).
            gRq = np.zeros((3, 3), np.float32)
            for c in range(3):
                s = np.exp(log_scales[i, c])
                g_s = _ZERO
                for r in range(3):
                    gm = _TWO * (V[r, 0] * M[0, c] + V[r, 1] * M[1, c] + V[r, 2] * M[2, c])
                    g_s += gm * Rc[r, c]
                    gRc = gm * s
                    for k in range(3):  # R_c = R_cam R_q: dL/dR_q = R_camᵀ dL/dR_c
                        gRq[k, c] += Rm[r, k] * gRc
                g_ls[i, c] = g_s * s
            w, x, y, z, n = _unit_quat(i, quats)
            gw = _TWO * (-z * gRq[0, 1] + y * gRq[0, 2] + z * gRq[1, 0] - x * gRq[1, 2] - y * gRq[2, 0] + x * gRq[2, 1])
            gx = _TWO * (y * gRq[0, 1] + z * gRq[0, 2] + y * gRq[1, 0] - _TWO * x * gRq[1, 1] - w * gRq[1, 2]
                         + z * gRq[2, 0] + w * gRq[2, 1] - _TWO * x * gRq[2, 2])
            gy = _TWO * (-_TWO * y * gRq[0, 0] + x * gRq[0, 1] + w * gRq[0, 2] + x * gRq[1, 0] + z * gRq[1, 2]
                         - w * gRq[2, 0] + z * gRq[2, 1] - _TWO * y * gRq[2, 2])
            gz = _TWO * (-_TWO * z * gRq[0, 0] - w * gRq[0, 1] + x * gRq[0, 2] + w * gRq[1, 0] - _TWO * z * gRq[1, 1]
                         + y * gRq[1, 2] + x * gRq[2, 0] + y * gRq[2, 1])
            if n > _F(1e-12):  # q̂ = q / |q|: remove the radial part
                dot = w * gw + x * gx + y * gy + z * gz
                inv_n = _ONE / n
                g_quats[i, 0] = (gw - w * dot) * inv_n
                g_quats[i, 1] = (gx - x * dot) * inv_n
                g_quats[i, 2] = (gy - y * dot) * inv_n
                g_quats[i, 3] = (gz - z * dot) * inv_n
            else:
                g_quats[i, 0] = gw / _F(1e-12)
                g_quats[i, 1] = gx / _F(1e-12)
                g_quats[i, 2] = gy / _F(1e-12)
                g_quats[i, 3] = gz / _F(1e-12)
        # J -> z, ux, uy; (ux, uy) = clamped (x/z, y/z); mean2d = (fx x/z + cx, fy y/z + cy); depth = z.
        x, y = pc[i, 0], pc[i, 1]
        inv_z2 = inv_z * inv_z
        g_ux = -fx * inv_z * g_j02
        g_uy = -fy * inv_z * g_j12
        g_z = (-fx * inv_z2 * g_j00 + fx * ux * inv_z2 * g_j02 - fy * inv_z2 * g_j11 + fy * uy * inv_z2 * g_j12
               + g_depth[v])
        g_x = fx * inv_z * g_out[v, 0]
        g_y = fy * inv_z * g_out[v, 1]
        g_z -= fx * x * inv_z2 * g_out[v, 0] + fy * y * inv_z2 * g_out[v, 1]
        if lo_x <= rx <= hi_x:
            g_x += g_ux * inv_z
            g_z -= g_ux * x * inv_z2
        if lo_y <= ry <= hi_y:
            g_y += g_uy * inv_z
            g_z -= g_uy * y * inv_z2
        for k in range(3):  # pc = R_cam m + t
            g_means[i, k] = Rm[0, k] * g_x + Rm[1, k] * g_y + Rm[2, k] * g_z
        o = _ONE / (_ONE + np.exp(-logits[i]))
        g_logits[i] = g_out[v, 8] * o * (_ONE - o)


# ---------------------------------------------------------------------------------------------
# Tile binning


@njit(inline="always", cache=True, error_model="numpy")
def _tile_box(mx, my, r, tile, tiles_x, tiles_y):
    """Tiles of the support box (the torch rasterizer's rule): tx0, tx1, ty0, ty1 (inclusive)."""
    ft = _F(tile)
    tx0 = min(max(np.int64(np.floor((mx - r + _HALF) / ft)), 0), tiles_x - 1)
    tx1 = min(max(np.int64(np.floor((mx + r + _HALF) / ft)), 0), tiles_x - 1)
    ty0 = min(max(np.int64(np.floor((my - r + _HALF) / ft)), 0), tiles_y - 1)
    ty1 = min(max(np.int64(np.floor((my + r + _HALF) / ft)), 0), tiles_y - 1)
    return tx0, tx1, ty0, ty1


@njit(inline="always", cache=True, error_model="numpy")
def _gap(t, c, tile):
    """Distance from coordinate c to the pixel-centre span [t·tile, t·tile + tile − 1] (0 inside)."""
    lo = _F(t * tile)
    return max(max(lo - c, c - (lo + _F(tile - 1))), _ZERO)


@njit(parallel=True, cache=True, error_model="numpy")
def _bin_count(geo, tile, tiles_x, tiles_y, n_chunks, counts, per_gauss):
    """counts[chunk, tile] and per_gauss[g]: tiles whose pixel-centre rectangle the support circle reaches."""
    P = geo.shape[0]
    for ch in prange(n_chunks):
        for g in range(ch * P // n_chunks, (ch + 1) * P // n_chunks):
            mx, my, r = geo[g, 0], geo[g, 1], geo[g, 6]
            r2 = r * r
            tx0, tx1, ty0, ty1 = _tile_box(mx, my, r, tile, tiles_x, tiles_y)
            n = 0
            for ty in range(ty0, ty1 + 1):
                dy = _gap(ty, my, tile)
                for tx in range(tx0, tx1 + 1):
                    dx = _gap(tx, mx, tile)
                    if dy * dy + dx * dx <= r2:
                        counts[ch, ty * tiles_x + tx] += 1
                        n += 1
            per_gauss[g] = n


@njit(parallel=True, cache=True, error_model="numpy")
def _bin_fill(geo, tile, tiles_x, tiles_y, n_chunks, offsets, gauss_start, lists, slots):
    """Fill the tile lists (Gaussian ids, depth order) and each Gaussian's slots (positions in ``lists``)."""
    P = geo.shape[0]
    for ch in prange(n_chunks):
        for g in range(ch * P // n_chunks, (ch + 1) * P // n_chunks):
            mx, my, r = geo[g, 0], geo[g, 1], geo[g, 6]
            r2 = r * r
            tx0, tx1, ty0, ty1 = _tile_box(mx, my, r, tile, tiles_x, tiles_y)
            j = gauss_start[g]
            for ty in range(ty0, ty1 + 1):
                dy = _gap(ty, my, tile)
                for tx in range(tx0, tx1 + 1):
                    dx = _gap(tx, mx, tile)
                    if dy * dy + dx * dx <= r2:
                        t = ty * tiles_x + tx
                        pos = offsets[ch, t]
                        offsets[ch, t] = pos + 1
                        lists[pos] = g
                        slots[j] = pos
                        j += 1


@njit(cache=True, error_model="numpy")
def _bin_offsets(counts):
    """Tile starts (n_tiles + 1,) and per-chunk write offsets (n_chunks, n_tiles) from the counts."""
    n_chunks, n_tiles = counts.shape
    start = np.zeros(n_tiles + 1, np.int64)
    offsets = np.empty((n_chunks, n_tiles), np.int64)
    s = 0
    for t in range(n_tiles):
        start[t] = s
        for ch in range(n_chunks):
            offsets[ch, t] = s
            s += counts[ch, t]
    start[n_tiles] = s
    return start, offsets


# ---------------------------------------------------------------------------------------------
# Compositing


# Vectorisation (each choice measured, docs/splat.md). A tile's pixels are visited in blocks of
# _BLOCK consecutive pixels (2 rows of an 8-px tile): a loop with a compile-time trip count that LLVM
# turns into two independent AVX2 vectors per step (8-pixel steps were 1.7× slower, 32 slower too).
# The loops index with unsigned integers (numba wraps negative signed indices around, which hides
# the affine addresses from LLVM's loop vectorizer: "cannot identify array bounds"), and every
# per-pixel value of a tile lives in ONE scratch array of rows of _PX_MAX pixels, so LLVM sees
# constant distances between the rows instead of needing a runtime alias check per pair of arrays
# (it refuses those for short loops, and the loop stays scalar). Rows of the scratch array:
_BLOCK = 16
_PX_MAX = 256 + _BLOCK  # a 16 × 16 tile, plus one block of slack (pixels past the tile stay dead)
_S_T, _S_LAST, _S_X, _S_Y = 0, 1, 2, 3  # T (forward: −T once stopped), last contributor (a float), x, y
_S_ACC = 4  # forward: 5 rows of Σ w f
_S_G = 4  # backward: 5 rows of dL/d(output)
_S_GS = 9  # backward: Σ_{j>k} w_j g·f_j
_S_PIX = 10  # backward: 11 rows of each pixel's terms of the per-Gaussian gradient sums
_S_ROWS_FWD, _S_ROWS_BWD = 9, 21
_TABLE_COLS = 16  # columns of the geometry table (:func:`_geometry_table`)
_COPY = 64  # forward: list entries copied at a time


@njit(inline="always", cache=True, error_model="numpy")
def _blocks(my, rad, y0, rows, tile):
    """Pixel blocks (inclusive) holding the tile rows that the support box [my − rad, my + rad] covers.

    Returns (b0, b1); b0 > b1 when there are none. Pixels of these blocks outside the box have
    α < 1/255 (skipped), so whole blocks may be composited.
    """
    r0 = max(np.int64(np.ceil(my - rad)) - y0, 0)
    r1 = min(np.int64(np.floor(my + rad)) - y0, rows - 1)
    return (r0 * tile) // _BLOCK, ((r1 + 1) * tile - 1) // _BLOCK if r1 >= r0 else -1


@njit(inline="always", cache=True, error_model="numpy")
def _copy_rows(table, lists, paired, start, n, out):
    """out[i] = table[lists[start + i]] (or table[start + i] when ``paired``) for i < n.

    A tile's Gaussians in consecutive memory: independent loads in a tight loop (many cache misses in
    flight at once), after which the compositing reads contiguous rows (−20 % forward and backward
    time at 50 k Gaussians against reading the scattered rows inside the compositing loop).
    """
    for i in range(n):
        g = start + i if paired else lists[start + i]
        for c in range(_TABLE_COLS):
            out[i, c] = table[g, c]


@njit(parallel=True, cache=True, error_model="numpy")
def _pair_table(table, lists):
    """(pairs, 16): the geometry table's row of every (tile, list entry), in list order.

    Built when gradients are needed: the forward reads it, the backward reads each row once more and
    then writes that pair's gradients over it.
    """
    out = np.empty((lists.shape[0], table.shape[1]), np.float32)
    for i in prange(lists.shape[0]):
        g = lists[i]
        for c in range(table.shape[1]):
            out[i, c] = table[g, c]
    return out


@njit(inline="always", cache=True, error_model="numpy")
def _tile_origin(t, tiles_x, tile, width, height):
    ty = t // tiles_x
    x0, y0 = (t - ty * tiles_x) * tile, ty * tile
    return x0, y0, min(tile, height - y0), min(tile, width - x0)


@njit(inline="always", cache=True, error_model="numpy")
def _tile_pixels(st, x0, y0, tile):
    """Pixel coordinates in st[_S_X], st[_S_Y]; returns the number of blocks of the tile."""
    for q in range(_PX_MAX):
        r = q // tile
        st[_S_X, q] = _F(x0 + q - r * tile)
        st[_S_Y, q] = _F(y0 + r)
    return (tile * tile) // _BLOCK


@njit(cache=True, error_model="numpy", fastmath={"reassoc"})
def _sum_terms(st, b0, b1, S):
    """S[q] = Σ of st[_S_PIX + q, p] over the pixels of blocks b0..b1, q < 11.

    The only kernel compiled with a fast-math flag: ``reassoc`` lets LLVM sum in vector lanes and
    reduce them at the end (the sequential sum took 20 of 48 ms of the backward at 50 k Gaussians,
    single thread; this one 9). The order is fixed in the compiled code, so results are the same on
    every run and for every thread count; no α is computed here.
    """
    lo, hi = np.uint64(b0 * _BLOCK), np.uint64((b1 + 1) * _BLOCK)
    for q in range(_GRAD_COLS):
        r = np.uint64(_S_PIX + q)
        v = _ZERO
        for p in range(lo, hi):
            v += st[r, p]
        S[q] = v


@njit(parallel=True, cache=True, error_model="numpy")
def _composite_forward(table, lists, paired, tile_start, order, tile, tiles_x, width, height, rgb, depth, alpha,
                       t_final, last):
    """Front-to-back compositing, one tile per task; writes rgb (H, W, 3), depth (H, W), alpha (H, W),
    t_final (H, W) and last (H, W).

    ``table``: the geometry table (:func:`_geometry_table`) with the tile lists ``lists``, or, when
    ``paired``, the pair table (:func:`_pair_table`; ``lists`` unused). ``last`` = list position of
    each pixel's last contributor (−1: none). ``tile`` is 8 or 16.
    """
    for it in prange(order.shape[0]):
        t = order[it]
        x0, y0, rows, cols = _tile_origin(t, tiles_x, tile, width, height)
        st = np.zeros((_S_ROWS_FWD, _PX_MAX), np.float32)
        n_blocks = _tile_pixels(st, x0, y0, tile)
        block_live = np.zeros(n_blocks, np.int64)  # pixels of each block still compositing
        for q in range(_PX_MAX):
            # T > 0 while the pixel composites; −T once it has stopped (pixels outside the image or the
            # tile start stopped), so one row carries both the transmittance and the live flag.
            r, c = q // tile, q % tile
            inside = (q < tile * tile) and (r < rows) and (c < cols)
            st[_S_T, q] = _ONE if inside else -_ONE
            st[_S_LAST, q] = -_ONE
            if inside:
                block_live[q // _BLOCK] += 1
        n_live = rows * cols
        s0 = tile_start[t]
        n_list = tile_start[t + 1] - s0
        geo = np.empty((_COPY, _TABLE_COLS), np.float32)
        for k in range(n_list):
            g = k % _COPY
            if g == 0:  # the next rows of the list, copied together (independent loads, then contiguous reads)
                _copy_rows(table, lists, paired, s0 + k, min(_COPY, n_list - k), geo)
            mx, my, a2, b2, c2, o, rad = geo[g, 0], geo[g, 1], geo[g, 2], geo[g, 3], geo[g, 4], geo[g, 5], geo[g, 6]
            f0, f1, f2, f3, f4 = geo[g, 7], geo[g, 8], geo[g, 9], geo[g, 10], geo[g, 11]
            b0, b1 = _blocks(my, rad, y0, rows, tile)  # only these blocks hold pixels with α ≥ 1/255
            kf = _F(k)
            for blk in range(b0, b1 + 1):
                if block_live[blk] == 0:  # every pixel of this block has stopped
                    continue
                stopped = False
                base = np.uint64(blk * _BLOCK)
                for c in range(np.uint64(_BLOCK)):
                    p = base + c
                    _, al = _alpha(st[_S_X, p] - mx, st[_S_Y, p] - my, a2, b2, c2, o)
                    tp = st[_S_T, p]
                    tn = tp * (_ONE - al)
                    ok = (al >= _AMIN) & (tp > _ZERO)
                    use = ok & (tn > _TSTOP)
                    stop = ok & (tn <= _TSTOP)
                    au = al if use else _ZERO
                    w = au * tp
                    st[_S_ACC, p] += w * f0
                    st[_S_ACC + 1, p] += w * f1
                    st[_S_ACC + 2, p] += w * f2
                    st[_S_ACC + 3, p] += w * f3
                    st[_S_ACC + 4, p] += w * f4
                    # Updates as products, not selects: LLVM turns a select into a masked store,
                    # which is slow on AMD cores. tp·(1 − 0) = tp exactly; k and last are integers.
                    st[_S_T, p] = tp * (_ONE - au) * (-_ONE if stop else _ONE)
                    lp = st[_S_LAST, p]
                    st[_S_LAST, p] = lp + (kf - lp) * (_ONE if use else _ZERO)
                    stopped |= stop
                if stopped:
                    n = 0
                    for c in range(_BLOCK):
                        n += st[_S_T, blk * _BLOCK + c] > _ZERO
                    n_live -= block_live[blk] - n
                    block_live[blk] = n
            if n_live == 0:  # a tile leaves its list once all its pixels have stopped
                break
        for r in range(rows):
            for c in range(cols):
                p = r * tile + c
                y, x = y0 + r, x0 + c
                rgb[y, x, 0], rgb[y, x, 1], rgb[y, x, 2] = st[_S_ACC, p], st[_S_ACC + 1, p], st[_S_ACC + 2, p]
                depth[y, x], alpha[y, x] = st[_S_ACC + 3, p], st[_S_ACC + 4, p]
                t_final[y, x] = abs(st[_S_T, p])
                last[y, x] = np.int32(st[_S_LAST, p])


@njit(parallel=True, cache=True, error_model="numpy")
def _composite_backward(geo, tile_start, order, tile, tiles_x, width, height, g_rgb, g_depth, g_alpha, t_final,
                        last):
    """Back-to-front gradients per tile, written over the pair table ``geo`` (one row per (tile, list entry)).

    ``g_rgb`` (H, W, 3), ``g_depth``, ``g_alpha`` (H, W): dL/d(the forward's outputs). Once read (it is
    not needed again), each row's first 11 columns become dL/d(mx, my, a, b, c, o, r, g, b, z, 1) of
    that entry's Gaussian from that tile's pixels: no separate gradient buffer of that size.
    """
    buf = geo
    for it in prange(order.shape[0]):
        t = order[it]
        x0, y0, rows, cols = _tile_origin(t, tiles_x, tile, width, height)
        st = np.zeros((_S_ROWS_BWD, _PX_MAX), np.float32)
        n_blocks = _tile_pixels(st, x0, y0, tile)
        for q in range(_PX_MAX):
            st[_S_LAST, q] = -_ONE
        block_last = np.full(n_blocks, -1, np.int64)  # per block, the largest last contributor
        for r in range(rows):
            for c in range(cols):
                p = r * tile + c
                y, x = y0 + r, x0 + c
                st[_S_T, p] = t_final[y, x]
                st[_S_LAST, p] = _F(last[y, x])
                block_last[p // _BLOCK] = max(block_last[p // _BLOCK], np.int64(last[y, x]))
                st[_S_G, p], st[_S_G + 1, p], st[_S_G + 2, p] = g_rgb[y, x, 0], g_rgb[y, x, 1], g_rgb[y, x, 2]
                st[_S_G + 3, p], st[_S_G + 4, p] = g_depth[y, x], g_alpha[y, x]
        kmax = block_last.max()
        s0 = tile_start[t]
        for k in range(kmax + 1, tile_start[t + 1] - s0):
            for q in range(_GRAD_COLS):
                buf[s0 + k, q] = _ZERO
        S = np.empty(_GRAD_COLS, np.float32)
        for k in range(kmax, -1, -1):
            g = s0 + k  # the pair table's row of this (tile, list entry)
            mx, my, a2, b2, c2, o, rad = geo[g, 0], geo[g, 1], geo[g, 2], geo[g, 3], geo[g, 4], geo[g, 5], geo[g, 6]
            f0, f1, f2, f3, f4 = geo[g, 7], geo[g, 8], geo[g, 9], geo[g, 10], geo[g, 11]
            ca, cb, cc = geo[g, 12], geo[g, 13], geo[g, 14]  # the conic (a, b, c)
            b0, b1 = _blocks(my, rad, y0, rows, tile)
            while b0 <= b1 and block_last[b0] < k:  # blocks whose pixels all stopped before this Gaussian
                b0 += 1
            while b1 >= b0 and block_last[b1] < k:
                b1 -= 1
            kf = _F(k)
            for blk in range(b0, b1 + 1):
                base = np.uint64(blk * _BLOCK)
                for c in range(np.uint64(_BLOCK)):
                    p = base + c
                    dx = st[_S_X, p] - mx
                    dy = st[_S_Y, p] - my
                    raw, al = _alpha(dx, dy, a2, b2, c2, o)
                    ok = (al >= _AMIN) & (kf <= st[_S_LAST, p])
                    inv = _ONE / (_ONE - al)
                    tp = st[_S_T, p]
                    tk = tp * inv  # T before this Gaussian
                    w = al * tk if ok else _ZERO
                    G0, G1, G2 = st[_S_G, p], st[_S_G + 1, p], st[_S_G + 2, p]
                    G3, G4 = st[_S_G + 3, p], st[_S_G + 4, p]
                    gf = G0 * f0 + G1 * f1 + G2 * f2 + G3 * f3 + G4 * f4
                    gs = st[_S_GS, p]
                    # dL/dα = T_k g·f_k − Σ_{j>k} w_j g·f_j / (1 − α_k); × α = dL/d(−σ) (0 where clamped)
                    gp = (tk * gf - gs * inv) * al if ok & (raw <= _AMAX) else _ZERO
                    # this pixel's terms of the 11 sums (stored, summed below in a fixed order)
                    st[_S_PIX, p] = gp * dx
                    st[_S_PIX + 1, p] = gp * dy
                    st[_S_PIX + 2, p] = gp * dx * dx
                    st[_S_PIX + 3, p] = gp * dx * dy
                    st[_S_PIX + 4, p] = gp * dy * dy
                    st[_S_PIX + 5, p] = gp
                    st[_S_PIX + 6, p] = w * G0
                    st[_S_PIX + 7, p] = w * G1
                    st[_S_PIX + 8, p] = w * G2
                    st[_S_PIX + 9, p] = w * G3
                    st[_S_PIX + 10, p] = w * G4
                    st[_S_GS, p] = gs + w * gf
                    st[_S_T, p] = tk if ok else tp
            _sum_terms(st, b0, b1, S)
            # −σ = −(½a dx² + b dx dy + ½c dy²) with dx = x − mx: d(−σ)/dmx = a dx + b dy, d(−σ)/da = −½dx², ...
            row = s0 + k
            buf[row, 0] = ca * S[0] + cb * S[1]
            buf[row, 1] = cb * S[0] + cc * S[1]
            buf[row, 2] = -_HALF * S[2]
            buf[row, 3] = -S[3]
            buf[row, 4] = -_HALF * S[4]
            buf[row, 5] = S[5] / o
            for q in range(_N_FEATS):
                buf[row, 6 + q] = S[6 + q]


@njit(parallel=True, cache=True, error_model="numpy")
def _gather_pairs(buf, slots, gauss_start, out):
    """out[g] = Σ of buf rows at g's slots, in slot order (deterministic)."""
    for g in prange(out.shape[0]):
        for q in range(_GRAD_COLS):
            out[g, q] = _ZERO
        for j in range(gauss_start[g], gauss_start[g + 1]):
            pos = slots[j]
            for q in range(_GRAD_COLS):
                out[g, q] += buf[pos, q]


# ---------------------------------------------------------------------------------------------
# torch glue


def _sync_threads() -> None:
    """numba's thread count = torch's (``run.torch_threads`` governs both), within numba's pool size."""
    n = max(1, min(torch.get_num_threads(), numba.config.NUMBA_NUM_THREADS))
    if numba.get_num_threads() != n:
        numba.set_num_threads(n)


def _camera(K: torch.Tensor, width: int, height: int) -> np.ndarray:
    """(fx, fy, cx, cy, lo_x, hi_x, lo_y, hi_y) float32, the Jacobian clamp as project_gaussians."""
    fx, fy, cx, cy = (float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
    tan_x, tan_y = 0.5 * width / fx, 0.5 * height / fy
    lo_x, hi_x = -(cx + 0.5) / fx - (CLAMP_FOV - 1) * tan_x, (width - 0.5 - cx) / fx + (CLAMP_FOV - 1) * tan_x
    lo_y, hi_y = -(cy + 0.5) / fy - (CLAMP_FOV - 1) * tan_y, (height - 0.5 - cy) / fy + (CLAMP_FOV - 1) * tan_y
    return np.array([fx, fy, cx, cy, lo_x, hi_x, lo_y, hi_y], np.float32)


class _Project(torch.autograd.Function):
    """Projection of float32 Gaussians, front to back: index, mean2d, conic, cov2d, opacity, depth, radius."""

    @staticmethod
    def forward(ctx, means, log_scales, quats, opacity_logits, T_cam_scene, K, width, height, near):
        R = T_cam_scene[:3, :3].to(dtype=means.dtype)
        t = T_cam_scene[:3, 3].to(dtype=means.dtype)
        # The camera-frame centres are project_gaussians' torch product, so camera z (the depth order) is
        # the same; everything after it is numpy or numba (no torch threads, whose OpenMP team costs a
        # time slice per operation on a busy machine).
        pc = (means @ R.T + t).numpy()
        keep = np.flatnonzero(pc[:, 2] > np.float32(near))
        everyone = keep.shape[0] == pc.shape[0]

        def kept(x: torch.Tensor) -> np.ndarray:
            x = x.detach().numpy()
            return x if everyone else x[keep]

        if not everyone:
            pc = pc[keep]
        ls, q, lo = kept(log_scales), kept(quats), kept(opacity_logits)
        Rm = np.ascontiguousarray(R.numpy())
        cam = _camera(K, width, height)
        n = pc.shape[0]
        out = np.empty((n, 9), np.float32)
        radius = np.empty(n, np.int64)
        vis = np.empty(n, np.bool_)
        if n:
            _project_forward(pc, ls, q, lo, Rm, cam, width, height, out, radius, vis)
        rows = _visible_by_depth(vis, np.ascontiguousarray(pc[:, 2])) if n else np.zeros(0, np.int64)
        ctx.state = (keep, everyone, rows, pc, ls, q, lo, Rm, cam, means.shape[0], log_scales.shape[1])
        ctx.set_materialize_grads(False)  # unused outputs (cov2d, often) get no zero-filled gradient
        index = torch.from_numpy(rows if everyone else keep[rows])
        radius = torch.from_numpy(radius[rows])
        ctx.mark_non_differentiable(index, radius)
        out = out[rows]
        # separate outputs, not views of one: their gradients then reach backward without slice-backward
        # copies (each a torch operation)
        mean2d, conic, cov2d = (torch.from_numpy(np.ascontiguousarray(out[:, a:b])) for a, b in ((0, 2), (2, 5), (5, 8)))
        return (index, mean2d, conic, cov2d, torch.from_numpy(np.ascontiguousarray(out[:, 8])),
                torch.from_numpy(pc[rows, 2]), radius)

    @staticmethod
    def backward(ctx, _g_index, g_mean2d, g_conic, g_cov2d, g_opacity, g_depth, _g_radius):
        keep, everyone, rows, pc, ls, q, lo, Rm, cam, N, n_scales = ctx.state
        ctx.state = None
        P = rows.shape[0]
        g_geo = np.zeros((P, 9), np.float32)
        for g, a, b in ((g_mean2d, 0, 2), (g_conic, 2, 5), (g_cov2d, 5, 8)):
            if g is not None:
                g_geo[:, a:b] = g.numpy()
        if g_opacity is not None:
            g_geo[:, 8] = g_opacity.numpy()
        g_depth = np.zeros(P, np.float32) if g_depth is None else np.ascontiguousarray(g_depth.numpy(), np.float32)
        n = pc.shape[0]
        g_m = np.zeros((n, 3), np.float32)
        g_ls = np.zeros((n, n_scales), np.float32)
        aniso = n_scales == 3
        g_q = np.zeros((n, 4) if aniso else (0, 4), np.float32)
        g_lo = np.zeros(n, np.float32)
        if rows.shape[0]:
            _sync_threads()
            _project_backward(rows, pc, ls, q, lo, Rm, cam, g_geo, g_depth, g_m, g_ls, g_q, g_lo)

        def full(g: np.ndarray) -> torch.Tensor:
            if not everyone:
                g_all = np.zeros((N, *g.shape[1:]), np.float32)
                g_all[keep] = g
                g = g_all
            return torch.from_numpy(g)

        return full(g_m), full(g_ls), full(g_q) if aniso else None, full(g_lo), None, None, None, None, None


@dataclass
class _Plan:
    """Tile lists of one view (numpy, no gradients)."""

    tile: int
    tiles_x: int
    tiles_y: int
    tile_start: np.ndarray  # (n_tiles + 1,) int64
    lists: np.ndarray  # (pairs,) int32 Gaussian (row) ids, each tile's in depth order
    gauss_start: np.ndarray  # (P + 1,) int64 start of each Gaussian's slots
    slots: np.ndarray  # (pairs,) int64 positions in ``lists``, grouped by Gaussian
    order: np.ndarray  # (n_tiles,) int64 processing order (:func:`_balanced_order`)


def _plan(geo: np.ndarray, width: int, height: int, tile: int) -> _Plan:
    """Tile lists of the geometry table's Gaussians (columns 0, 1, 6: centre and support radius)."""
    tiles_x, tiles_y = -(-width // tile), -(-height // tile)
    n_tiles = tiles_x * tiles_y
    P = geo.shape[0]
    n_chunks = max(1, min(4 * numba.get_num_threads(), P))
    counts = np.zeros((n_chunks, n_tiles), np.int64)
    per_gauss = np.empty(P, np.int64)
    if P:
        _bin_count(geo, tile, tiles_x, tiles_y, n_chunks, counts, per_gauss)
    tile_start, offsets = _bin_offsets(counts)
    gauss_start = np.zeros(P + 1, np.int64)
    np.cumsum(per_gauss, out=gauss_start[1:])
    pairs = int(tile_start[-1])
    lists = np.empty(pairs, np.int32)
    slots = np.empty(pairs, np.int64)
    if pairs:
        _bin_fill(geo, tile, tiles_x, tiles_y, n_chunks, offsets, gauss_start, lists, slots)
    return _Plan(tile, tiles_x, tiles_y, tile_start, lists, gauss_start, slots,
                 _balanced_order(np.diff(tile_start), numba.get_num_threads()))


def _balanced_order(cost: np.ndarray, n_threads: int) -> np.ndarray:
    """Tile order whose equal contiguous parts (numba's static ``prange`` schedule, one per thread) cost alike.

    Tiles sorted by ``cost`` (list length) are dealt to the threads in snake order (0, 1, …, n−1,
    n−1, …, 0, …), longest first within each part.
    """
    by_cost = np.argsort(-cost, kind="stable")
    if n_threads <= 1:
        return by_cost
    lane = np.arange(by_cost.shape[0]) % (2 * n_threads)
    part = np.where(lane < n_threads, lane, 2 * n_threads - 1 - lane)
    return by_cost[np.argsort(part, kind="stable")]


def _geometry_table(mean2d: np.ndarray, conic: np.ndarray, opacity: np.ndarray, radius: np.ndarray,
                    colors: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """(P, 16) float32 rows, one 64-byte line per Gaussian, that the binning and compositing kernels read.

    Columns: mx, my, (½a, b, ½c)·log₂e (the exponent in log₂ units), o, support radius, the 5
    features (r, g, b, z, 1), the conic (a, b, c) for the gradients, 1 unused.
    """
    P = mean2d.shape[0]
    table = np.zeros((P, 16), np.float32)
    log2e = np.float32(1.0 / math.log(2.0))
    table[:, 0:2] = mean2d
    table[:, 2] = np.float32(0.5) * conic[:, 0] * log2e
    table[:, 3] = conic[:, 1] * log2e
    table[:, 4] = np.float32(0.5) * conic[:, 2] * log2e
    table[:, 5] = opacity
    table[:, 6] = radius
    table[:, 7:10] = colors
    table[:, 10] = depth
    table[:, 11] = 1.0
    table[:, 12:15] = conic
    return table


class _Composite(torch.autograd.Function):
    """Compositing of the projected Gaussians: (rgb (H, W, 3), depth Σwz (H, W), alpha Σw (H, W)).

    Inputs: the projection's mean2d (P, 2), conic (P, 3), opacity (P,) and depth (P,), the model's
    colours (N, 3) and the visible Gaussians' index (P,) into them. ``info`` (a list) receives the
    number of tile-Gaussian pairs.
    """

    @staticmethod
    def forward(ctx, mean2d, conic, opacity, depth, colors, index, radius, width, height, tile, info):
        idx = index.numpy()
        table = _geometry_table(mean2d.detach().numpy(), conic.detach().numpy(), opacity.detach().numpy(),
                                radius.numpy(), colors.detach().numpy()[idx], depth.detach().numpy())
        plan = _plan(table, width, height, tile)
        rgb = np.zeros((height, width, 3), np.float32)
        dep = np.zeros((height, width), np.float32)
        alpha = np.zeros((height, width), np.float32)
        t_final = np.ones((height, width), np.float32)
        last = np.full((height, width), -1, np.int32)
        # With gradients, the pair table is built once for both passes (its rows then hold the per-pair
        # gradients); without, the forward copies each tile's rows as it goes (no pairs × 64-byte table:
        # fresh memory costs ~1 ms per MB of page faults on this VM).
        need_grad = any(ctx.needs_input_grad[:5])
        pairs = _pair_table(table, plan.lists) if need_grad and plan.lists.shape[0] else None
        if plan.lists.shape[0]:
            _composite_forward(table if pairs is None else pairs, plan.lists, pairs is not None, plan.tile_start,
                               plan.order, plan.tile, plan.tiles_x, width, height, rgb, dep, alpha, t_final, last)
        info.append(int(plan.lists.shape[0]))
        ctx.state = (pairs, plan, t_final, last, idx, table.shape[0], colors.shape[0], width, height)
        ctx.set_materialize_grads(False)
        return torch.from_numpy(rgb), torch.from_numpy(dep), torch.from_numpy(alpha)

    @staticmethod
    def backward(ctx, g_rgb, g_depth, g_alpha):
        pairs, plan, t_final, last, idx, P, N, width, height = ctx.state
        ctx.state = None
        grads = np.zeros((P, _GRAD_COLS), np.float32)
        if pairs is not None:
            _sync_threads()
            def arr(g: torch.Tensor | None, shape: tuple[int, ...]) -> np.ndarray:
                return np.zeros(shape, np.float32) if g is None else np.ascontiguousarray(g.numpy(), np.float32)

            _composite_backward(pairs, plan.tile_start, plan.order, plan.tile, plan.tiles_x, width, height,
                                arr(g_rgb, (height, width, 3)), arr(g_depth, (height, width)),
                                arr(g_alpha, (height, width)), t_final, last)
            _gather_pairs(pairs, plan.slots, plan.gauss_start, grads)  # the pair table now holds gradients
        g_colors = np.zeros((N, 3), np.float32)
        g_colors[idx] = grads[:, 6:9]
        g = torch.from_numpy(grads)
        return g[:, 0:2], g[:, 2:5], g[:, 5], g[:, 9], torch.from_numpy(g_colors), None, None, None, None, None, None


def rasterize_numba(gaussians: Gaussians, camera: RasterCamera, tile: int = DEFAULT_TILE) -> RasterOutput:
    """Render colour, accumulated depth and silhouette of one view with the compiled CPU rasterizer.

    Same arguments, rules and outputs as :func:`nvsgrasp.splat.rasterize.rasterize` (CPU tensors only);
    differentiable w.r.t. all Gaussian tensors. Computes in float32: float64 inputs are converted
    and the outputs (and so the gradients) come back as float64.

    Args:
        gaussians: the splat's tensors (CPU). camera: the view.
        tile: tile edge, px (8 = one AVX2 vector per tile row).

    Returns:
        :class:`RasterOutput`; ``projected`` holds the visible Gaussians sorted front to back (its
        tensors take part in autograd), ``elements`` = pairs × tile² (upper bound of what is composited).

    Raises:
        ValueError: a tensor on a non-CPU device, or a tile other than 8 or 16.

    Example:
        >>> out = rasterize_numba(Gaussians(means, log_scales, quats, logits, colors), RasterCamera(T, K, 320, 180))
        >>> out.rgb.shape, out.alpha.shape
        (torch.Size([180, 320, 3]), torch.Size([180, 320]))
    """
    for name, x in gaussians._asdict().items():
        if x.device.type != "cpu":
            raise ValueError(f"rasterize_numba: {name} must be a CPU tensor, got device {x.device}")
    if tile not in (8, 16):
        raise ValueError(f"rasterize_numba: tile must be 8 or 16 (whole AVX2 vectors per row), got {tile}")
    dtype, width, height = gaussians.means.dtype, camera.width, camera.height
    f32 = [x.to(torch.float32) for x in gaussians]
    _sync_threads()
    T = camera.T_cam_scene.detach().cpu().to(torch.float32)
    proj = Projected(*_Project.apply(*f32[:4], T, camera.K, width, height, camera.near))
    info: list[int] = []
    rgb, dep, alpha = _Composite.apply(proj.mean2d, proj.conic, proj.opacity, proj.depth, f32[4], proj.index,
                                       proj.radius, width, height, tile, info)
    if dtype != torch.float32:
        rgb, dep, alpha = rgb.to(dtype), dep.to(dtype), alpha.to(dtype)
    return RasterOutput(rgb, dep, alpha, proj, info[0], info[0] * tile * tile)

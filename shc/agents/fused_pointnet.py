"""Fused PointNet encoder core: per-point MLP + masked max/sum pooling in one kernel.

:class:`shc.agents.networks.PointEncoder` computes, per frame, ``h = elu(elu(p @ W1 + b1)
@ W2 + b2)`` for each of the frame's N points and then pools ``h`` over the points
(masked max and masked mean). Written as plain JAX, XLA materialises the per-point
activations (F frames x N points x (H1 + H2) floats) in HBM and reads them back
several times in the forward and backward passes; with N = 1000 that traffic is
the dominant cost of a training step. This module keeps them on-chip.

Design
------
Forward kernel (``_fwd_kernel``), a Pallas kernel for the GPU Triton backend:

* grid: one program per ``block_frames`` frames. A program loops over its frames
  and, within a frame, over the points in blocks of ``block_points`` (a
  ``fori_loop``). N is padded up to a multiple of ``block_points`` with masked-out
  points.
* per point block: layer 1 (input width D = 3) is computed as D rank-1 updates
  ``x[:, k:k+1] * W1[k:k+1, :]`` (a dot with K = 3 is not possible in Triton, which
  needs every dot dimension >= 16, and padding the points to 16 coordinates would
  multiply the point traffic by 5); every further layer is a ``lax.dot_general``
  on the tensor cores; ELU in registers.
* running per-frame masked max, masked sum (and, for the differentiated call,
  the number of points attaining the max) are carried in registers and written
  once per frame: HBM traffic is the points, the mask, the weights and
  [F, H_last] outputs.

Backward (``jax.custom_vjp``; ``_bwd_kernel``): the per-point activations are
recomputed block by block (same code, same block size as the forward), the
pooled cotangents are scattered back onto the points

    dh[p] = mask[p] * ([h[p] == hmax] * d_hmax / ties + d_hsum)

(``ties`` = number of valid points attaining the max, from the forward: this is
exactly how ``jnp.max`` splits its gradient), pushed through the layers and
accumulated into per-program partial weight gradients, written to outputs of
shape [num_programs, ...] and summed in JAX afterwards (no atomics). Each
backward program handles ``bwd_block_frames`` frames so that the partials stay
small. Points and mask get zero cotangents: they are observations, not trained.

Widths that are not a power of two >= 16 (a Triton requirement on block shapes
and dot dimensions) are zero-padded in the wrapper: a padded unit has zero weights
and bias, so its activation is elu(0) = 0 and it influences nothing; its outputs
and gradients are sliced away.

The max gradient relies on the backward's recomputation of the last layer being
bitwise equal to the forward's (``h[p] == hmax``). Both kernels trace the same
``_mlp_block`` with the same shapes and dot precision, so they do; keep it that
way when editing (same ``block_points``, ``precision`` and ``compute_dtype`` in
both, which the wrapper guarantees).

Public API: :func:`fused_point_pool` (two layers, the PointEncoder case),
:func:`fused_point_mlp_pool` (any depth), :func:`reference_point_pool` /
:func:`reference_point_mlp_pool` (plain JAX, same semantics). Picking the kernel on a
GPU and plain JAX elsewhere is ``networks.PointEncoder``'s job (``impl="pallas"``).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Sequence

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plgpu

__all__ = ["fused_point_pool", "fused_point_mlp_pool", "reference_point_pool",
           "reference_point_mlp_pool"]

_MIN_DIM = 16           # Triton: block dims and every dot dimension >= 16
_MAX_IN = 16            # layer-1 input width, unrolled into rank-1 updates
_COMPUTE_DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}


# ----------------------------------------------------------------------------- helpers

def _elu(z):
    """elu(z) = z if z > 0 else expm1(z) (jax.nn.elu with alpha = 1)."""
    return jnp.where(z > 0, z, jnp.expm1(jnp.minimum(z, 0.0)))


def _elu_grad_from_out(h):
    """d elu / dz written with the output h = elu(z): 1 if z > 0 else exp(z) = h + 1.

    (h > 0 iff z > 0.) Same expression as JAX's expm1 derivative, so the gradient
    agrees with ``jax.grad`` of the reference bit for bit in the elementwise part."""
    return jnp.where(h > 0, 1.0, h + 1.0)


def _pow2_at_least(n: int, lo: int = _MIN_DIM) -> int:
    return max(lo, 1 << (int(n) - 1).bit_length())


def _is_pow2(n: int) -> bool:
    return n > 0 and (n & (n - 1)) == 0


@dataclasses.dataclass(frozen=True)
class _Config:
    """Static kernel configuration (hashable: a custom_vjp nondiff argument)."""
    n_in: int                     # layer-1 input width D (3 for xyz)
    widths: tuple[int, ...]       # padded layer widths (powers of two >= 16)
    n_points: int                 # padded N (multiple of block_points)
    block_points: int
    block_frames: int
    bwd_block_frames: int
    num_warps: int | None
    num_stages: int | None
    bwd_num_warps: int | None
    bwd_num_stages: int | None
    compute_dtype: str
    precision: jax.lax.Precision | None
    exact_ties: bool
    interpret: bool

    @property
    def cdt(self):
        return _COMPUTE_DTYPES[self.compute_dtype]


def _dot(a, b, cfg: _Config, contract=((1,), (0,))):
    """2-D dot in ``cfg.compute_dtype`` with float32 accumulation."""
    a = a.astype(cfg.cdt)
    b = b.astype(cfg.cdt)
    return jax.lax.dot_general(a, b, (contract, ((), ())), precision=cfg.precision,
                               preferred_element_type=jnp.float32)


def _load_params(cfg: _Config, w_refs, b_refs):
    """Weights into registers, once per program (loop-invariant)."""
    w0_rows = [w_refs[0][pl.ds(k, 1), :] for k in range(cfg.n_in)]       # D x [1, H1]
    ws = [w_refs[l][...].astype(cfg.cdt) for l in range(1, len(cfg.widths))]
    bs = [b_ref[...] for b_ref in b_refs]                                 # [1, H_l]
    return w0_rows, ws, bs


def _load_block(cfg: _Config, pts_ref, mask_ref, f, j):
    """Point block j of local frame f: D coordinate columns [bp, 1] and mask [bp, 1]."""
    bp = cfg.block_points
    s = pl.multiple_of(j * bp, bp)
    cols = [pts_ref[f, pl.ds(s, bp), pl.ds(k, 1)] for k in range(cfg.n_in)]
    m = mask_ref[f, pl.ds(s, bp), :]
    return cols, m


def _mlp_block(cfg: _Config, cols, w0_rows, ws, bs):
    """Per-point MLP on one block: returns the activations [h_1, ..., h_L], h_l [bp, H_l].

    Shared by the forward and the backward kernel (the backward's ``h == hmax``
    test needs the recomputation to be bitwise identical)."""
    z = bs[0]
    for k in range(cfg.n_in):
        z = z + cols[k] * w0_rows[k]                                      # [bp, H1]
    hs = [_elu(z)]
    for l, w in enumerate(ws, start=1):
        hs.append(_elu(_dot(hs[-1], w, cfg) + bs[l]))
    return hs


# ----------------------------------------------------------------------------- kernels

def _fwd_kernel(cfg: _Config, with_ties: bool, pts_ref, mask_ref, *refs):
    """Blocks: pts [Fb, Np, D], mask [Fb, Np, 1] (f32 0/1), W_l, b_l [1, H_l];
    outputs hmax, hsum (, ties) [Fb, H_L]."""
    nl = len(cfg.widths)
    w_refs, b_refs, out_refs = refs[:nl], refs[nl:2 * nl], refs[2 * nl:]
    hmax_ref, hsum_ref = out_refs[0], out_refs[1]
    ties_ref = out_refs[2] if with_ties else None
    H = cfg.widths[-1]
    w0_rows, ws, bs = _load_params(cfg, w_refs, b_refs)
    n_blocks = cfg.n_points // cfg.block_points

    def frame(f, carry):
        def block(j, acc):
            cols, m = _load_block(cfg, pts_ref, mask_ref, f, j)
            h = _mlp_block(cfg, cols, w0_rows, ws, bs)[-1]               # [bp, H]
            valid = m > 0.0                                              # [bp, 1]
            hm = jnp.where(valid, h, -jnp.inf)
            bmax = jnp.max(hm, axis=0, keepdims=True)                    # [1, H]
            bsum = jnp.sum(jnp.where(valid, h, 0.0), axis=0, keepdims=True)
            rmax, rsum = acc[0], acc[1]
            nmax = jnp.maximum(rmax, bmax)
            out = (nmax, rsum + bsum)
            if with_ties:
                # Invalid points are -inf and only tie with an all-invalid max,
                # which a later valid block overrides (the frame then has hmax
                # > -inf); an all-invalid frame gets no max gradient anyway.
                bties = jnp.sum(jnp.where(hm == bmax, 1.0, 0.0), axis=0, keepdims=True)
                out += (jnp.where(rmax == nmax, acc[2], 0.0)
                        + jnp.where(bmax == nmax, bties, 0.0),)
            return out

        init = (jnp.full((1, H), -jnp.inf, jnp.float32), jnp.zeros((1, H), jnp.float32))
        if with_ties:
            init += (jnp.zeros((1, H), jnp.float32),)
        acc = jax.lax.fori_loop(0, n_blocks, block, init)
        rmax = acc[0]
        hmax_ref[pl.ds(f, 1), :] = jnp.where(rmax > -jnp.inf, rmax, 0.0)
        hsum_ref[pl.ds(f, 1), :] = acc[1]
        if with_ties:
            ties_ref[pl.ds(f, 1), :] = acc[2]
        return carry

    jax.lax.fori_loop(0, cfg.block_frames, frame, 0)


def _bwd_kernel(cfg: _Config, pts_ref, mask_ref, hmax_ref, gmax_ref, gsum_ref, *refs):
    """Blocks: pts [Fb, Np, D], mask [Fb, Np, 1], hmax / gmax / gsum [Fb, H_L],
    W_l, W_l^T (l >= 1), b_l [1, H_l]; outputs (this program's partial sums)
    dW_0 [D, H_1], dW_l [H_{l-1}, H_l], db_l [1, H_l]."""
    nl = len(cfg.widths)
    w_refs = refs[:nl]
    wt_refs = refs[nl:2 * nl - 1]
    b_refs = refs[2 * nl - 1:3 * nl - 1]
    dw_refs = refs[3 * nl - 1:4 * nl - 1]
    db_refs = refs[4 * nl - 1:]
    w0_rows, ws, bs = _load_params(cfg, w_refs, b_refs)
    wts = [r[...].astype(cfg.cdt) for r in wt_refs]                      # [H_l, H_{l-1}]
    n_blocks = cfg.n_points // cfg.block_points

    def frame(f, acc):
        hmax = hmax_ref[pl.ds(f, 1), :]                                  # [1, H]
        gmax = gmax_ref[pl.ds(f, 1), :]
        gsum = gsum_ref[pl.ds(f, 1), :]

        def block(j, acc):
            dw0, dws, dbs = acc
            cols, m = _load_block(cfg, pts_ref, mask_ref, f, j)
            hs = _mlp_block(cfg, cols, w0_rows, ws, bs)
            valid = m > 0.0
            dh = jnp.where(valid, jnp.where(hs[-1] == hmax, gmax + gsum, gsum), 0.0)
            dws, dbs = list(dws), list(dbs)
            for l in range(nl - 1, -1, -1):
                dz = dh * _elu_grad_from_out(hs[l])                       # [bp, H_l]
                dbs[l] = dbs[l] + jnp.sum(dz, axis=0, keepdims=True)
                if l > 0:
                    dws[l - 1] = dws[l - 1] + _dot(hs[l - 1], dz, cfg, ((0,), (0,)))
                    dh = _dot(dz, wts[l - 1], cfg)                       # [bp, H_{l-1}]
                else:
                    dw0 = tuple(dw0[k] + jnp.sum(cols[k] * dz, axis=0, keepdims=True)
                                for k in range(cfg.n_in))
            return dw0, tuple(dws), tuple(dbs)

        return jax.lax.fori_loop(0, n_blocks, block, acc)

    w = cfg.widths
    init = (tuple(jnp.zeros((1, w[0]), jnp.float32) for _ in range(cfg.n_in)),
            tuple(jnp.zeros((w[l - 1], w[l]), jnp.float32) for l in range(1, nl)),
            tuple(jnp.zeros((1, w[l]), jnp.float32) for l in range(nl)))
    dw0, dws, dbs = jax.lax.fori_loop(0, cfg.bwd_block_frames, frame, init)
    for k in range(cfg.n_in):
        dw_refs[0][pl.ds(k, 1), :] = dw0[k]
    for l in range(1, nl):
        dw_refs[l][...] = dws[l - 1]
    for l in range(nl):
        db_refs[l][...] = dbs[l]


# ----------------------------------------------------------------------------- calls

def _const_spec(shape):
    return pl.BlockSpec(tuple(shape), lambda i: (0,) * len(shape))


def _compiler_params(num_warps, num_stages):
    if num_warps is None and num_stages is None:
        return None
    return plgpu.CompilerParams(num_warps=num_warps, num_stages=num_stages)


def _forward_call(cfg: _Config, pts, msk, ws, bs, with_ties: bool):
    F = pts.shape[0]
    Fb, Np, D, H = cfg.block_frames, cfg.n_points, cfg.n_in, cfg.widths[-1]
    n_out = 3 if with_ties else 2
    out_spec = pl.BlockSpec((Fb, H), lambda i: (i, 0))
    return pl.pallas_call(
        functools.partial(_fwd_kernel, cfg, with_ties),
        out_shape=[jax.ShapeDtypeStruct((F, H), jnp.float32)] * n_out,
        grid=(F // Fb,),
        in_specs=[pl.BlockSpec((Fb, Np, D), lambda i: (i, 0, 0)),
                  pl.BlockSpec((Fb, Np, 1), lambda i: (i, 0, 0))]
                 + [_const_spec(w.shape) for w in ws] + [_const_spec(b.shape) for b in bs],
        out_specs=[out_spec] * n_out,
        compiler_params=_compiler_params(cfg.num_warps, cfg.num_stages),
        interpret=cfg.interpret,
        name="fused_point_pool_fwd",
    )(pts, msk, *ws, *bs)


def _backward_call(cfg: _Config, pts, msk, ws, bs, hmax, gmax, gsum):
    F = pts.shape[0]
    Fb, Np, D, H = cfg.bwd_block_frames, cfg.n_points, cfg.n_in, cfg.widths[-1]
    P = F // Fb
    nl = len(cfg.widths)
    wts = [w.T for w in ws[1:]]
    frame_spec = pl.BlockSpec((Fb, H), lambda i: (i, 0))
    dw_shapes = [(D, cfg.widths[0])] + [(cfg.widths[l - 1], cfg.widths[l]) for l in range(1, nl)]
    db_shapes = [(1, w) for w in cfg.widths]
    out_shapes = dw_shapes + db_shapes
    outs = pl.pallas_call(
        functools.partial(_bwd_kernel, cfg),
        out_shape=[jax.ShapeDtypeStruct((P,) + s, jnp.float32) for s in out_shapes],
        grid=(P,),
        in_specs=[pl.BlockSpec((Fb, Np, D), lambda i: (i, 0, 0)),
                  pl.BlockSpec((Fb, Np, 1), lambda i: (i, 0, 0)),
                  frame_spec, frame_spec, frame_spec]
                 + [_const_spec(w.shape) for w in ws] + [_const_spec(w.shape) for w in wts]
                 + [_const_spec(b.shape) for b in bs],
        out_specs=[pl.BlockSpec((None,) + s, lambda i: (i, 0, 0)) for s in out_shapes],
        compiler_params=_compiler_params(cfg.bwd_num_warps, cfg.bwd_num_stages),
        interpret=cfg.interpret,
        name="fused_point_pool_bwd",
    )(pts, msk, hmax, gmax, gsum, *ws, *wts, *bs)
    outs = [jnp.sum(o, axis=0) for o in outs]                            # no atomics
    return tuple(outs[:nl]), tuple(outs[nl:])


@functools.partial(jax.custom_vjp, nondiff_argnums=(0,))
def _pool_core(cfg: _Config, pts, msk, ws, bs):
    """Padded core: pts [Fp, Np, D], msk f32 [Fp, Np, 1], ws / bs padded tuples ->
    (hmax, hsum) [Fp, H_L]."""
    hmax, hsum = _forward_call(cfg, pts, msk, ws, bs, with_ties=False)
    return hmax, hsum


def _pool_core_fwd(cfg: _Config, pts, msk, ws, bs):
    outs = _forward_call(cfg, pts, msk, ws, bs, with_ties=cfg.exact_ties)
    hmax, hsum = outs[0], outs[1]
    ties = outs[2] if cfg.exact_ties else None
    return (hmax, hsum), (pts, msk, ws, bs, hmax, ties)


def _pool_core_bwd(cfg: _Config, res, cts):
    pts, msk, ws, bs, hmax, ties = res
    d_hmax, d_hsum = cts
    # Frames without a valid point have ties = 0 (or garbage counted among -inf):
    # no point matches them in the backward, so the value of gmax there is moot.
    gmax = d_hmax if ties is None else d_hmax / jnp.maximum(ties, 1.0)
    dws, dbs = _backward_call(cfg, pts, msk, ws, bs, hmax, gmax, d_hsum)
    dws = tuple(d.astype(w.dtype) for d, w in zip(dws, ws))
    dbs = tuple(d.astype(b.dtype) for d, b in zip(dbs, bs))
    # Points and mask are observations (not trained): zero cotangents.
    return jnp.zeros_like(pts), jnp.zeros_like(msk), dws, dbs


_pool_core.defvjp(_pool_core_fwd, _pool_core_bwd)


# ----------------------------------------------------------------------------- checks

def _check_inputs(points, mask, layers):
    points = jnp.asarray(points)
    mask = jnp.asarray(mask)
    if points.ndim != 3:
        raise ValueError(f"points must be [F, N, D]; got shape {points.shape}")
    if points.dtype != jnp.float32:
        raise ValueError(f"points must be float32; got {points.dtype}")
    F, N, D = points.shape
    if mask.shape != (F, N):
        raise ValueError(f"mask must be [F, N] = {(F, N)} to match points; got {mask.shape}")
    if not (mask.dtype == jnp.bool_ or jnp.issubdtype(mask.dtype, jnp.integer)
            or jnp.issubdtype(mask.dtype, jnp.floating)):
        raise ValueError(f"mask must be bool (or 0/1 numeric); got {mask.dtype}")
    if len(layers) == 0:
        raise ValueError("need at least one (w, b) layer")
    d_in = D
    for l, (w, b) in enumerate(layers):
        w, b = jnp.asarray(w), jnp.asarray(b)
        if w.ndim != 2 or w.shape[0] != d_in:
            raise ValueError(f"layer {l}: w must be [{d_in}, H]; got shape {w.shape}")
        if b.shape != (w.shape[1],):
            raise ValueError(f"layer {l}: b must be [{w.shape[1]}]; got shape {b.shape}")
        if w.dtype != jnp.float32 or b.dtype != jnp.float32:
            raise ValueError(f"layer {l}: weights must be float32; got {w.dtype}, {b.dtype}")
        d_in = w.shape[1]
    if D > _MAX_IN:
        raise ValueError(f"point width D = {D} > {_MAX_IN} (layer 1 is unrolled over D)")
    return points, mask


# ----------------------------------------------------------------------------- public

def fused_point_mlp_pool(points, mask, layers: Sequence[tuple], *,
                         block_points: int = 128, block_frames: int = 1,
                         bwd_block_frames: int | None = None,
                         num_warps: int | None = 4, num_stages: int | None = 2,
                         bwd_num_warps: int | None = 4, bwd_num_stages: int | None = 2,
                         compute_dtype: str = "float32",
                         precision: jax.lax.Precision | None = None,
                         exact_ties: bool = True, interpret: bool | None = None):
    """Fused per-point ELU MLP of any depth + masked max / sum pooling.

    Args:
      points: f32 [F, N, D] (frames flattened; D <= 16, 3 for xyz).
      mask: [F, N] bool (nonzero = valid point).
      layers: sequence of (w [H_{l-1}, H_l], b [H_l]) float32, H_0 = D; every layer
        is followed by ELU.
      block_points: points per inner block (power of two >= 16); N is padded up to
        a multiple of it with masked-out points.
      block_frames: frames per forward program.
      bwd_block_frames: frames per backward program (each writes one set of partial
        weight gradients); None picks about 2048 programs (at least 1 frame each).
      num_warps, num_stages / bwd_num_warps, bwd_num_stages: Triton compiler
        parameters of the forward / backward kernel (None: Pallas defaults).
      compute_dtype: "float32" or "bfloat16" for the dots (layers >= 2, and the
        backward dots), accumulated in float32; layer 1, ELU and pooling stay f32.
      precision: ``lax.Precision`` of the dots; None is the backend default (TF32 on
        the GPU for float32, like XLA's default), ``HIGHEST`` for IEEE float32.
      exact_ties: count the points attaining each max in the forward and split the
        max gradient among them like ``jnp.max``; False skips the count (a little
        less forward work) and gives every tied point the full gradient.
      interpret: Pallas interpret mode; None means interpret unless
        ``jax.default_backend() == "gpu"``.

    Returns:
      hmax f32 [F, H_L] (0 for frames without a valid point), hsum f32 [F, H_L]
      (masked sum), count f32 [F] (valid points per frame). Differentiable w.r.t.
      the layer weights (custom VJP); points and mask get zero cotangents.
    """
    layers = [tuple(wb) for wb in layers]
    for l, wb in enumerate(layers):
        if len(wb) != 2:
            raise ValueError(f"layer {l}: expected a (w, b) pair; got {len(wb)} items")
    points, mask = _check_inputs(points, mask, layers)
    if not (isinstance(block_points, int) and _is_pow2(block_points)
            and block_points >= _MIN_DIM):
        raise ValueError(f"block_points must be a power of two >= {_MIN_DIM}; "
                         f"got {block_points!r}")
    if not (isinstance(block_frames, int) and block_frames >= 1):
        raise ValueError(f"block_frames must be a positive int; got {block_frames!r}")
    if bwd_block_frames is not None and not (isinstance(bwd_block_frames, int)
                                             and bwd_block_frames >= 1):
        raise ValueError(f"bwd_block_frames must be a positive int or None; "
                         f"got {bwd_block_frames!r}")
    if compute_dtype not in _COMPUTE_DTYPES:
        raise ValueError(f"compute_dtype {compute_dtype!r}; choose one of "
                         f"{sorted(_COMPUTE_DTYPES)}")
    if interpret is None:
        interpret = jax.default_backend() != "gpu"

    F, N, D = points.shape
    widths = tuple(int(w.shape[1]) for w, _ in layers)
    pwidths = tuple(_pow2_at_least(h) for h in widths)
    if bwd_block_frames is None:
        bwd_block_frames = max(1, -(-F // 2048))
    Fp = -(-F // math.lcm(block_frames, bwd_block_frames)) * math.lcm(block_frames,
                                                                     bwd_block_frames)
    Np = -(-N // block_points) * block_points
    cfg = _Config(n_in=D, widths=pwidths, n_points=Np, block_points=block_points,
                  block_frames=block_frames, bwd_block_frames=bwd_block_frames,
                  num_warps=num_warps, num_stages=num_stages,
                  bwd_num_warps=bwd_num_warps, bwd_num_stages=bwd_num_stages,
                  compute_dtype=compute_dtype, precision=precision,
                  exact_ties=bool(exact_ties), interpret=bool(interpret))

    valid = mask if mask.dtype == jnp.bool_ else mask != 0
    count = jnp.sum(valid, axis=1, dtype=jnp.float32)
    pts = points
    msk = valid.astype(jnp.float32)
    if (Fp, Np) != (F, N):
        pts = jnp.pad(pts, ((0, Fp - F), (0, Np - N), (0, 0)))
        msk = jnp.pad(msk, ((0, Fp - F), (0, Np - N)))
    msk = msk[..., None]                                                 # [Fp, Np, 1]
    ws, bs, d_in = [], [], D
    for (w, b), h, hp in zip(layers, widths, pwidths):
        ws.append(jnp.pad(w, ((0, d_in - w.shape[0]), (0, hp - h))))
        bs.append(jnp.pad(b, (0, hp - h))[None, :])
        d_in = hp
    hmax, hsum = _pool_core(cfg, pts, msk, tuple(ws), tuple(bs))
    return hmax[:F, :widths[-1]], hsum[:F, :widths[-1]], count


def fused_point_pool(points, mask, w1, b1, w2, b2, *, block_points: int = 128,
                     interpret: bool | None = None, **kwargs):
    """PointEncoder core, fused: two ELU layers per point, then masked pooling.

    Args:
      points: f32 [F, N, 3]; mask: bool [F, N];
      w1: f32 [3, H1], b1: f32 [H1], w2: f32 [H1, H2], b2: f32 [H2].
      block_points, interpret and ``**kwargs`` (block_frames, bwd_block_frames,
        num_warps, num_stages, bwd_num_warps, bwd_num_stages, compute_dtype,
        precision, exact_ties): see :func:`fused_point_mlp_pool`.

    Returns:
      (hmax f32 [F, H2], hsum f32 [F, H2], count f32 [F]); the caller forms
      mean = hsum / max(count, 1), the concat and the embedding.
    """
    return fused_point_mlp_pool(points, mask, [(w1, b1), (w2, b2)],
                                block_points=block_points, interpret=interpret, **kwargs)


def reference_point_mlp_pool(points, mask, layers: Sequence[tuple], *,
                             compute_dtype: str = "float32", precision=None):
    """Plain-JAX reference of :func:`fused_point_mlp_pool` (same shapes / semantics).

    Materialises the per-point activations; differentiable by ordinary autodiff
    (including w.r.t. points). ``compute_dtype="bfloat16"`` rounds the inputs of
    the dots of layers >= 2 to bfloat16 like the kernel."""
    layers = [tuple(wb) for wb in layers]
    points, mask = _check_inputs(points, mask, layers)
    if compute_dtype not in _COMPUTE_DTYPES:
        raise ValueError(f"compute_dtype {compute_dtype!r}; choose one of "
                         f"{sorted(_COMPUTE_DTYPES)}")
    cdt = _COMPUTE_DTYPES[compute_dtype]
    (w, b), rest = layers[0], layers[1:]
    h = jax.nn.elu(jnp.einsum("fnd,dh->fnh", points, w, precision=precision) + b)
    for w, b in rest:
        h = jax.nn.elu(jnp.einsum("fnd,dh->fnh", h.astype(cdt), w.astype(cdt),
                                  precision=precision,
                                  preferred_element_type=jnp.float32) + b)
    m = (mask if mask.dtype == jnp.bool_ else mask != 0)[..., None]
    valid = jnp.any(m, axis=1)
    hmax = jnp.where(valid, jnp.max(jnp.where(m, h, -jnp.inf), axis=1), 0.0)
    hsum = jnp.sum(jnp.where(m, h, 0.0), axis=1)
    count = jnp.sum(m[..., 0], axis=1, dtype=jnp.float32)
    return hmax, hsum, count


def reference_point_pool(points, mask, w1, b1, w2, b2, **kwargs):
    """Plain-JAX reference of :func:`fused_point_pool`: (hmax, hsum, count)."""
    return reference_point_mlp_pool(points, mask, [(w1, b1), (w2, b2)], **kwargs)

"""Fused PointNet pooling kernel (shc.agents.fused_pointnet) in Pallas interpret mode."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from shc.agents import fused_pointnet as fp

F, N, H1, H2 = 6, 40, 32, 64
BP = 16                 # 40 points -> 48 padded, 3 point blocks per frame
KW = dict(block_points=BP, block_frames=2, bwd_block_frames=4, interpret=True)


def _data(seed=0, n_frames=F, n_points=N, widths=(H1, H2)):
    ks = jax.random.split(jax.random.key(seed), 4 + 2 * len(widths))
    pts = jax.random.normal(ks[0], (n_frames, n_points, 3), jnp.float32)
    mask = jax.random.uniform(ks[1], (n_frames, n_points)) < 0.7
    mask = mask.at[2].set(False)                     # fully masked frame
    mask = mask.at[4, 25:].set(False)                # last blocks of a frame masked
    mask = mask.at[0, 0].set(True)
    layers, d = [], 3
    for i, h in enumerate(widths):
        w = jax.random.normal(ks[4 + 2 * i], (d, h), jnp.float32) / np.sqrt(d)
        b = 0.3 * jax.random.normal(ks[5 + 2 * i], (h,), jnp.float32)
        layers.append((w, b))
        d = h
    r1 = jax.random.normal(ks[2], (n_frames, widths[-1]), jnp.float32)
    r2 = jax.random.normal(ks[3], (n_frames, widths[-1]), jnp.float32)
    return pts, mask, layers, r1, r2


def _plain(pts, mask, layers):
    """Independent plain-numpy (float64) PointNet pooling."""
    h = np.asarray(pts, np.float64)
    for w, b in layers:
        z = h @ np.asarray(w, np.float64) + np.asarray(b, np.float64)
        h = np.where(z > 0, z, np.expm1(np.minimum(z, 0)))
    m = np.asarray(mask)[..., None]
    count = m[..., 0].sum(1).astype(np.float64)
    hmax = np.where(count[:, None] > 0, np.where(m, h, -np.inf).max(1), 0.0)
    hsum = np.where(m, h, 0.0).sum(1)
    return hmax, hsum, count


def _loss(pool, pts, mask, r1, r2):
    def f(layers):
        hmax, hsum, count = pool(pts, mask, layers)
        return jnp.sum(hmax * r1) + jnp.sum(hsum * r2) + 0.0 * jnp.sum(count)
    return f


def _fused(**kw):
    return lambda pts, mask, layers: fp.fused_point_mlp_pool(pts, mask, layers, **{**KW, **kw})


def _ref(pts, mask, layers):
    return fp.reference_point_mlp_pool(pts, mask, layers)


@jax.jit
def _ref_run(pts, mask, layers, r1, r2):
    """Reference outputs and weight gradients (jitted: one compile, not one per op)."""
    return _ref(pts, mask, layers), jax.grad(_loss(_ref, pts, mask, r1, r2))(layers)


@jax.jit
def _ref_acts(pts, layers):
    """The reference's per-point activations, same ops as reference_point_mlp_pool."""
    h = pts
    for w, b in layers:
        h = jax.nn.elu(jnp.einsum("fnd,dh->fnh", h, w) + b)
    return h


@pytest.fixture(scope="module")
def two_layer():
    pts, mask, layers, r1, r2 = _data()
    (w1, b1), (w2, b2) = layers

    @jax.jit
    def run(pts, mask, w1, b1, w2, b2):
        out = fp.fused_point_pool(pts, mask, w1, b1, w2, b2, **KW)
        grads = jax.grad(_loss(_fused(), pts, mask, r1, r2))([(w1, b1), (w2, b2)])
        return out, grads

    out, grads = run(pts, mask, w1, b1, w2, b2)
    ref_out, ref_grads = _ref_run(pts, mask, layers, r1, r2)
    return dict(pts=pts, mask=mask, layers=layers, out=out, grads=grads,
                ref_out=ref_out, ref_grads=ref_grads)


def test_forward_matches_reference_and_plain(two_layer):
    out, ref = two_layer["out"], two_layer["ref_out"]
    plain = _plain(two_layer["pts"], two_layer["mask"], two_layer["layers"])
    for name, a, r, p in zip(("hmax", "hsum", "count"), out, ref, plain):
        assert a.shape == r.shape == p.shape and a.dtype == jnp.float32, name
        np.testing.assert_allclose(a, r, rtol=1e-5, atol=1e-5, err_msg=name)
        np.testing.assert_allclose(a, p, rtol=1e-5, atol=1e-5, err_msg=name)


def test_fully_masked_frame(two_layer):
    hmax, hsum, count = two_layer["out"]
    assert float(count[2]) == 0.0
    np.testing.assert_array_equal(hmax[2], 0.0)
    np.testing.assert_array_equal(hsum[2], 0.0)
    assert float(count[4]) == float(jnp.sum(two_layer["mask"][4]))


def test_grads_match_reference(two_layer):
    for (gw, gb), (rw, rb) in zip(two_layer["grads"], two_layer["ref_grads"]):
        for g, r in ((gw, rw), (gb, rb)):
            assert g.shape == r.shape
            scale = float(jnp.max(jnp.abs(r)))
            np.testing.assert_allclose(g, r, rtol=1e-4, atol=1e-4 * scale)


def test_ties_general_depth_and_padded_widths():
    """Three layers with widths that need padding (20 -> 32, 48 -> 64, 24 -> 32),
    duplicated points (exact ties in the max, whose gradient jnp.max splits) and
    the default frame blocking."""
    pts, mask, layers, r1, r2 = _data(seed=1, widths=(20, 48, 24))
    # Copy frame 1's arg-max point (for feature 0) to two other slots, in another block.
    h = _ref_acts(pts, layers)[1]
    top = int(jnp.argmax(jnp.where(mask[1], h[:, 0], -jnp.inf)))
    dup = jnp.array([top, (top + 7) % N, (top + 23) % N])
    pts = pts.at[1, dup].set(pts[1, top])
    mask = mask.at[1, dup].set(True)
    fused = _fused(block_frames=1, bwd_block_frames=None)
    run = jax.jit(lambda ls: (fused(pts, mask, ls),
                              jax.grad(_loss(fused, pts, mask, r1, r2))(ls)))
    out, grads = run(layers)
    ref_out, ref_grads = _ref_run(pts, mask, layers, r1, r2)
    for a, r in zip(out, ref_out):
        np.testing.assert_allclose(a, r, rtol=1e-5, atol=1e-5)
    # Exact ties really occur (the reference's jnp.max splits their gradient).
    h = _ref_acts(pts, layers)[1]
    assert int(jnp.sum(jnp.where(mask[1], h[:, 0], -jnp.inf) == ref_out[0][1, 0])) == 3
    for g, r in zip(jax.tree.leaves(grads), jax.tree.leaves(ref_grads)):
        scale = float(jnp.max(jnp.abs(r)))
        np.testing.assert_allclose(g, r, rtol=1e-4, atol=1e-4 * scale)


def test_bfloat16_dots_close_to_float32(two_layer):
    pts, mask, layers = two_layer["pts"], two_layer["mask"], two_layer["layers"]
    (w1, b1), (w2, b2) = layers
    out = jax.jit(lambda *a: fp.fused_point_pool(*a, compute_dtype="bfloat16", **KW))(
        pts, mask, w1, b1, w2, b2)
    ref = jax.jit(lambda *a: fp.reference_point_pool(*a, compute_dtype="bfloat16"))(
        pts, mask, w1, b1, w2, b2)
    for a, r, r32 in zip(out, ref, two_layer["ref_out"]):
        np.testing.assert_allclose(a, r, rtol=1e-5, atol=1e-4)      # same bf16 rounding
        np.testing.assert_allclose(a, r32, rtol=5e-2, atol=5e-2)


def test_bad_inputs_raise():
    pts, mask, layers, _, _ = _data()
    (w1, b1), (w2, b2) = layers
    with pytest.raises(ValueError, match="points must be"):
        fp.fused_point_pool(pts[0], mask, w1, b1, w2, b2, interpret=True)
    with pytest.raises(ValueError, match="float32"):
        fp.fused_point_pool(pts.astype(jnp.float16), mask, w1, b1, w2, b2, interpret=True)
    with pytest.raises(ValueError, match="mask must be"):
        fp.fused_point_pool(pts, mask[:, :-1], w1, b1, w2, b2, interpret=True)
    with pytest.raises(ValueError, match="layer 1"):
        fp.fused_point_pool(pts, mask, w1, b1, w2[:-1], b2, interpret=True)
    with pytest.raises(ValueError, match="block_points"):
        fp.fused_point_pool(pts, mask, w1, b1, w2, b2, block_points=24, interpret=True)
    with pytest.raises(ValueError, match="compute_dtype"):
        fp.fused_point_pool(pts, mask, w1, b1, w2, b2, compute_dtype="f16", interpret=True)


@pytest.mark.skipif(jax.default_backend() == "gpu",
                    reason="cross-lowering for CUDA is the CPU's check; a GPU compiles for real "
                           "(jax 0.11.2 on an H100 raised 'No supported GPU devices found' here)")
def test_lowers_for_triton():
    """The kernels lower to Triton IR for CUDA (no GPU needed; not compiled to PTX)."""
    S = jax.ShapeDtypeStruct
    args = (S((64, 1000, 3), jnp.float32), S((64, 1000), jnp.bool_),
            S((3, H1), jnp.float32), S((H1,), jnp.float32),
            S((H1, H2), jnp.float32), S((H2,), jnp.float32))

    def loss(pts, mask, *ws):
        hmax, hsum, _ = fp.fused_point_pool(pts, mask, *ws, interpret=False)
        return jnp.sum(hmax) + jnp.sum(hsum)

    f = jax.jit(jax.value_and_grad(loss, argnums=(2, 3, 4, 5)))
    text = f.trace(*args).lower(lowering_platforms=("cuda",)).as_text()
    assert text.count("__gpu$xla.gpu.triton") >= 2


# tests/conftest.py defaults JAX_PLATFORMS to cpu: on a GPU machine run
#   JAX_PLATFORMS=cuda python -m pytest tests/test_fused_pointnet.py -k gpu
@pytest.mark.skipif(jax.default_backend() != "gpu", reason="needs a GPU (JAX_PLATFORMS=cuda)")
@pytest.mark.parametrize("precision,tol,grad_tol", [(jax.lax.Precision.HIGHEST, 1e-4, 1e-3),
                                                    (None, 2e-2, 5e-2)])
def test_compiled_matches_reference_on_gpu(precision, tol, grad_tol, interpret=False):
    """Compiled Triton kernels vs the float32 reference. With the default (TF32)
    precision this also checks that the backward's recomputation finds the forward's
    maxima (a lost max gradient would show as a large hmax-gradient error)."""
    pts, mask, layers, r1, r2 = _data(n_frames=300, n_points=1000)
    hp = jax.lax.Precision.HIGHEST
    fused = lambda p, m, ls: fp.fused_point_mlp_pool(p, m, ls, interpret=interpret,
                                                     precision=precision)
    ref = lambda p, m, ls: fp.reference_point_mlp_pool(p, m, ls, precision=hp)
    out = jax.jit(fused)(pts, mask, layers)
    for a, r in zip(out, ref(pts, mask, layers)):
        np.testing.assert_allclose(a, r, rtol=tol, atol=tol * float(jnp.max(jnp.abs(r))))
    for rr2 in (r2, 0.0 * r2):                           # with and without the sum path
        grads = jax.jit(jax.grad(_loss(fused, pts, mask, r1, rr2)))(layers)
        ref_grads = jax.grad(_loss(ref, pts, mask, r1, rr2))(layers)
        for g, r in zip(jax.tree.leaves(grads), jax.tree.leaves(ref_grads)):
            scale = float(jnp.max(jnp.abs(r)))
            np.testing.assert_allclose(g, r, rtol=grad_tol, atol=grad_tol * scale)

"""How a vmap of align runs: a chunk of pairs at a time (ecc_jax.chunking)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ecc_jax as ej
from ecc_jax.chunking import (
    chunked_vmap,
    default_chunk,
    map_in_chunks,
    pairs_at_a_time,
    vmap_chunk,
)
from ecc_jax.methods import get_method
from ecc_jax.synthetic import shaky_stack

OPTIONS = dict(motion="euclidean", levels=2)


@pytest.fixture(scope="module")
def stack():
    frames, _ = shaky_stack(11, 48)
    return frames.astype(np.float32)


def test_a_vmap_runs_chunk_pairs_at_a_time_and_shared_leaves_stay_shared():
    seen = []

    def f(x):
        seen.append(x["shared"].shape)  # traced once per chunk width
        return {"y": jnp.sin(x["a"]) * x["shared"].sum()}

    chunked = chunked_vmap(f, 4)
    a, shared = jnp.arange(10.0), jnp.arange(3.0)
    out = jax.vmap(lambda a: chunked({"a": a, "shared": shared}))(a)
    np.testing.assert_allclose(out["y"], np.sin(np.arange(10.0)) * 3.0, rtol=1e-6)
    assert set(seen) == {(3,)}  # never broadcast to the batch
    jaxpr = str(jax.make_jaxpr(jax.vmap(lambda a: chunked({"a": a, "shared": shared})))(a))
    assert "scan" in jaxpr and "length=3" in jaxpr  # chunks of 4: 0-3, 4-7 and 6-9


@pytest.mark.parametrize("chunk", [1, 3, 4, 7, 9, 10, 16])
def test_map_in_chunks_is_the_vmap_in_equal_chunks_the_last_overlapping(chunk):
    xs = {"image": jnp.arange(10 * 6.0).reshape(10, 3, 2), "scale": jnp.arange(10.0)}

    def f(x):
        return {"sum": x["image"].sum() * x["scale"], "twice": 2 * x["image"]}

    expected = jax.vmap(f)(xs)
    found = jax.jit(lambda xs: map_in_chunks(f, xs, chunk))(xs)
    for key, value in expected.items():
        np.testing.assert_array_equal(found[key], value)
    jaxpr = str(jax.make_jaxpr(lambda xs: map_in_chunks(f, xs, chunk))(xs))
    if 1 < chunk < 10:  # the fewest chunks of one size: 4 x 3 (3), 3 x 4, 2 x 5 (7, 9)
        count = -(-10 // chunk)
        assert f"length={count}" in jaxpr
        overlap = 10 % -(-10 // count) != 0  # the last chunk's start is computed then
        assert ("dynamic_slice" in jaxpr) == overlap


def test_the_chunk_is_align_batchs_batch_size_else_the_platforms():
    fa_ecc = get_method("fa-ecc")
    assert vmap_chunk(fa_ecc, "linear", "implicit") == default_chunk(fa_ecc, "linear")
    with pairs_at_a_time(5):
        assert vmap_chunk(fa_ecc, "linear", "implicit") == 5
        assert vmap_chunk(fa_ecc, "linear", "unrolled") is None  # differentiated: all at once
    assert vmap_chunk(fa_ecc, "cubic", "implicit") == default_chunk(fa_ecc, "cubic")
    if jax.default_backend() == "cpu":
        expected = 16 if ej.gram.kernel_available() else 1
        assert default_chunk(fa_ecc, "linear") == expected
        assert default_chunk(fa_ecc, "cubic") == 1


def test_a_jitted_vmap_of_align_agrees_with_align_batch_and_with_all_at_once(stack):
    template, frames = stack[0], stack[1:]
    vmapped = jax.jit(jax.vmap(lambda i: ej.align(template, i, **OPTIONS)))
    chunked = vmapped(frames)  # 10 pairs: the default chunk, or all 10 if it is larger
    batch = ej.align_batch(template, frames, batch_size=3, **OPTIONS)
    with pairs_at_a_time(len(frames)):
        at_once = jax.jit(jax.vmap(lambda i: ej.align(template, i, **OPTIONS)))(frames)
    for other in (batch, at_once):
        np.testing.assert_allclose(chunked.warp, other.warp, atol=1e-5)
        np.testing.assert_array_equal(chunked.status, other.status)
        np.testing.assert_array_equal(chunked.iterations, other.iterations)
    assert np.all(ej.Status.ok(np.asarray(chunked.status)))


@pytest.mark.parametrize("adjoint", ["implicit", "unrolled"])
def test_gradients_through_a_vmap_of_align_are_those_of_each_pair(stack, adjoint):
    template, frames = stack[0], stack[1:6]
    options = dict(OPTIONS, adjoint=adjoint, max_iters=20)

    def shift(image):
        return ej.align(template, image, **options).params[1]

    with pairs_at_a_time(2):  # chunks of 2, 2 and 1 (implicit); unrolled: all at once
        batched = jax.jit(jax.grad(lambda f: jax.vmap(shift)(f).sum()))(frames)
    one_by_one = np.stack([jax.grad(shift)(f) for f in frames])
    np.testing.assert_allclose(batched, one_by_one, atol=1e-4 * np.abs(one_by_one).max())
    assert np.abs(one_by_one).max() > 0

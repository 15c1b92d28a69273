"""Every public entry compiles once per static configuration and input shapes.

A second call with the same shapes, dtypes and options but new array values must not trace,
lower or compile anything: with ``jax_log_compiles`` on, jax logs nothing, and jax.monitoring
reports no '/jax/core/compile/...' event. (A persistent-cache hit would still be traced and
lowered, so it is counted too.) Each case uses small real images and a configuration no other
test file compiles, so its first call compiles and its second must not.
"""

import collections
import contextlib
import dataclasses
import logging

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import real_image

import ecc_jax as ej
from ecc_jax import experiments
from ecc_jax.synthetic import shaky_stack

COMPILE_EVENTS = "/jax/core/compile/"  # jaxpr_trace, jaxpr_to_mlir_module, backend_compile


@dataclasses.dataclass
class Compilations:
    """What jax reported inside a :func:`compilations` block.

    Attributes:
        logs: the messages jax logged with ``jax_log_compiles`` on ("Finished tracing ...",
            "Compiling ...", "Finished XLA compilation ...", persistent-cache hits).
        events: counts of the '/jax/core/compile/...' duration events, by their last part
            (``jaxpr_trace_duration``, ``jaxpr_to_mlir_module_duration``,
            ``backend_compile_duration``).
    """

    logs: list[str] = dataclasses.field(default_factory=list)
    events: collections.Counter = dataclasses.field(default_factory=collections.Counter)

    @property
    def count(self) -> int:
        return len(self.logs) + sum(self.events.values())


class _Collect(logging.Handler):
    def __init__(self, messages: list[str]):
        super().__init__(logging.WARNING)
        self.messages = messages

    def emit(self, record: logging.LogRecord) -> None:
        self.messages.append(record.getMessage())


@contextlib.contextmanager
def compilations():
    """Record jax's compilation logs and events in the block (settings restored after)."""
    record = Compilations()

    def on_event(event: str, duration: float, **kwargs) -> None:
        if event.startswith(COMPILE_EVENTS):
            record.events[event.removeprefix(COMPILE_EVENTS)] += 1

    logger, handler = logging.getLogger("jax"), _Collect(record.logs)
    previous = jax.config.jax_log_compiles
    jax.config.update("jax_log_compiles", True)
    logger.addHandler(handler)
    jax.monitoring.register_event_duration_secs_listener(on_event)
    try:
        yield record
    finally:
        jax.monitoring.unregister_event_duration_listener(on_event)
        logger.removeHandler(handler)
        jax.config.update("jax_log_compiles", previous)


def second_call(fn, make_args) -> Compilations:
    """Call ``fn(*make_args(0))``, then record what ``fn(*make_args(1))`` compiles."""
    jax.block_until_ready(fn(*make_args(0)))
    args = make_args(1)
    with compilations() as record:
        jax.block_until_ready(fn(*args))
    return record


def noisy(x, seed: int) -> np.ndarray:
    """``x`` plus unit Gaussian noise: the same shape and dtype, new values."""
    return x + np.random.default_rng(seed).normal(size=np.shape(x)).astype(np.asarray(x).dtype)


TEMPLATE = real_image("camera", 28)
IMAGE = real_image("camera", 36)
SHIFT = np.array([[1.0, 0.0, 4.0], [0.0, 1.0, 4.0], [0.0, 0.0, 1.0]])  # template -> image
TEMPLATE_MASK = np.ones(TEMPLATE.shape, bool)
TEMPLATE_MASK[:3] = False


def pair(seed: int):
    return noisy(TEMPLATE, seed), noisy(IMAGE, seed)


def batch(seed: int, n: int = 3):
    templates, images = zip(*(pair(seed * n + k) for k in range(n)), strict=True)
    return np.stack(templates), np.stack(images)


# Each case: (fn, make_args(seed) -> the arguments of one call).
CASES = {
    "align": (
        lambda t, i, w: ej.align(t, i, init=w, template_mask=TEMPLATE_MASK, max_iters=7),
        lambda s: (*pair(s), SHIFT + 0.01 * s),
    ),
    "align search pyramid history": (
        lambda t, i: ej.align(t, i, init="search", levels=2, history=True, max_iters=6),
        pair,
    ),
    "align_batch vmap": (
        lambda t, i: ej.align_batch(t, i, motion="euclidean", max_iters=7),
        batch,
    ),
    "align_batch lax.map": (  # batched init, shared mask, new tol: all traced
        lambda t, i, w, tol: ej.align_batch(
            t, i, init=w, template_mask=TEMPLATE_MASK, tol=tol, max_iters=8, batch_size=2
        ),
        lambda s: (*batch(s), np.stack([SHIFT + 0.01 * s] * 3), 1e-3 * (s + 1)),
    ),
    "warp_image": (
        lambda i, w: ej.warp_image(i, w, (28, 27), interpolation="cubic", fill=np.nan),
        lambda s: (noisy(IMAGE, s), SHIFT[:2] + 0.01 * s),
    ),
    "ecc": (
        lambda t, i, w: ej.ecc(t, i, w, template_mask=TEMPLATE_MASK),
        lambda s: (*pair(s), SHIFT + 0.01 * s),
    ),
    "search_translation": (
        lambda t, i: ej.search_translation(t, i, TEMPLATE_MASK, min_overlap=0.4),
        pair,
    ),
    "masked_ncc": (lambda t, i: ej.masked_ncc(t, i, min_overlap=0.3), pair),
    "experiments.errors": (
        lambda pairs: experiments.errors(pairs, "fa-ecc", 4),
        lambda s: (
            experiments.make_pairs(jax.random.key(s), real_image("coins", 80), 3, 2.0, size=24),
        ),
    ),
}


@pytest.mark.parametrize("name", CASES)
def test_second_call_compiles_nothing(name):
    record = second_call(*CASES[name])
    assert record.count == 0, record


@pytest.mark.parametrize("reference", [0, "mean"])
def test_align_stack_compiles_in_its_first_chunk_only(reference):
    frames, _ = shaky_stack(7, 40, seed=3)
    options = dict(motion="euclidean", batch_size=2, max_iters=10, progress=False, track=True)
    after_chunk = []
    with compilations() as record:
        ej.align_stack(
            frames, reference, callback=lambda *_: after_chunk.append(record.count), **options
        )
    assert len(after_chunk) == 4 and after_chunk[0] > 0  # the first chunk compiled
    assert after_chunk[-1] == after_chunk[0], record  # the later ones did not
    with compilations() as record:  # nor does a second stack of the same shape
        ej.align_stack(noisy(frames, 1), reference, **options)
    assert record.count == 0, record


def test_the_counter_sees_a_new_shape():
    record = second_call(
        lambda i: ej.warp_image(i, SHIFT, (11, 13)), lambda s: (noisy(IMAGE[: 20 + s], s),)
    )
    assert any(m.startswith("Compiling") for m in record.logs), record
    assert record.events["jaxpr_trace_duration"] >= 1, record
    assert record.events["backend_compile_duration"] >= 1, record


def test_the_counter_sees_a_fresh_closure_compiled_again():
    """``align_batch``'s old fault: a ``lax.map`` of a fresh closure outside a jit."""
    x = jnp.arange(6.0)
    record = second_call(
        lambda v: jax.lax.map(lambda u: u * 2, v, batch_size=2), lambda s: (x + s,)
    )
    assert record.events["backend_compile_duration"] >= 1, record

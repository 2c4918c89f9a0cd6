"""The library's compiler options: XLA accepts them, nested calls run plain, a user's
``XLA_FLAGS`` wins."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxgrasp import backend

NO_BUFFER_FLAG = "--xla_backend_optimization_level=0"


def test_command_buffer_kinds_are_xla_names(monkeypatch):
    """Every kind in `COMMAND_BUFFERS` parses (a renamed kind would fail every library jit),
    and a top-level call compiles with them."""
    monkeypatch.setenv("XLA_FLAGS", NO_BUFFER_FLAG)
    assert backend.compiler_options() == {"xla_gpu_enable_command_buffer": backend.COMMAND_BUFFERS}
    assert {"WHILE", "CONDITIONAL"} <= set(backend.COMMAND_BUFFERS.split(","))
    step = backend.jit(
        lambda x: jax.lax.while_loop(lambda c: c[0] < 3, lambda c: (c[0] + 1, c[1] * 2), x))
    assert int(step((jnp.int32(0), jnp.int32(1)))[1]) == 8
    assert step._top() is not step._plain  # the call above went through the options' jit
    assert step._top()._cache_size() == 1 and step._plain._cache_size() == 0
    bad = jax.jit(lambda x: x + 1, compiler_options={"xla_gpu_enable_command_buffer": "LOOPS"})
    with pytest.raises(Exception, match="not a valid enum value"):
        bad(1.0)  # what a renamed kind would do


def test_user_xla_flags_keep_their_command_buffers(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--xla_gpu_enable_command_buffer=FUSION")
    assert backend.compiler_options() == {}
    kept = backend.jit(lambda x: x + 1)
    assert float(kept(1.0)) == 2.0 and kept._top() is kept._plain


def test_library_jit_nests_in_user_traces(monkeypatch):
    """Inside a user's jit, vmap, grad and loop body the library's jit runs plain (with its
    options it would raise), equal to the top-level call; its jit methods stay."""
    monkeypatch.setenv("XLA_FLAGS", NO_BUFFER_FLAG)
    double = backend.jit(lambda x: 2 * x)
    x = jnp.arange(3.0)
    expected = np.asarray(2 * x)
    np.testing.assert_array_equal(double(x), expected)
    np.testing.assert_array_equal(jax.jit(lambda y: double(y))(x), expected)
    np.testing.assert_array_equal(jax.vmap(double)(x), expected)
    np.testing.assert_array_equal(jax.grad(lambda y: double(y).sum())(x), np.full(3, 2.0))
    np.testing.assert_array_equal(jax.lax.fori_loop(0, 1, lambda i, y: double(y), x), expected)
    assert double.eval_shape(x).shape == (3,) and double.lower(x) is not None
    double.clear_cache()
    assert double._cache_size() == 0

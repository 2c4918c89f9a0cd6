"""The library's compiler options: XLA accepts them, and a user's ``XLA_FLAGS`` wins."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxgrasp import backend


def test_command_buffer_kinds_are_xla_names():
    """Every kind in `COMMAND_BUFFERS` parses (a renamed kind would fail every library jit)."""
    assert backend.compiler_options() == {"xla_gpu_enable_command_buffer": backend.COMMAND_BUFFERS}
    assert {"WHILE", "CONDITIONAL"} <= set(backend.COMMAND_BUFFERS.split(","))
    step = lambda x: jax.lax.while_loop(lambda c: c[0] < 3, lambda c: (c[0] + 1, c[1] * 2), x)
    assert int(backend.jit(step)((jnp.int32(0), jnp.int32(1)))[1]) == 8
    bad = jax.jit(lambda x: x + 1, compiler_options={"xla_gpu_enable_command_buffer": "LOOPS"})
    with pytest.raises(Exception, match="not a valid enum value"):
        bad(1.0)


def test_user_xla_flags_keep_their_command_buffers(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--xla_gpu_enable_command_buffer=FUSION")
    assert backend.compiler_options() == {}
    monkeypatch.setenv("XLA_FLAGS", "--xla_backend_optimization_level=0")
    assert "xla_gpu_enable_command_buffer" in backend.compiler_options()


def test_library_jit_nests_in_user_traces():
    """A library jit inside a user's jit, vmap and loop body runs (plain), and at top level
    equals them."""
    double = backend.jit(lambda x: 2 * x)
    x = jnp.arange(3.0)
    expected = np.asarray(2 * x)
    np.testing.assert_array_equal(double(x), expected)
    np.testing.assert_array_equal(jax.jit(lambda y: double(y))(x), expected)
    np.testing.assert_array_equal(jax.vmap(double)(x), expected)
    looped = jax.lax.fori_loop(0, 1, lambda i, y: double(y), x)
    np.testing.assert_array_equal(looped, expected)
    assert double._cache_size() >= 1

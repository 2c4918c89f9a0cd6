"""Batched finger IK: reachable targets solved, failures flagged, limits, warm start, gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxgrasp.hand import finger_tip, finger_tip_jacobian, fingertip_positions
from jaxgrasp.ik import finger_ik, hand_ik

N_TARGETS = 10_000
MIN_SUCCESS = 0.995
TOL = 1e-4  # m, the default success threshold
FD_STEP = 1e-6  # m
FD_RTOL, FD_ATOL = 1e-4, 1e-6  # rad/m


N_SMALL = 256  # one batch shape for the small cases, so they share one compilation
_solve_jit = jax.jit(
    lambda kin, fingers, targets, q_init, tol, iterations: hand_ik(
        kin, fingers, targets, q_init, tol=tol, iterations=iterations
    ),
    static_argnames="iterations",
)


def _solve(kin, fingers, targets, q_init=None, tol=TOL, iterations=10):
    """`hand_ik` under one jit with a fixed signature (so every call shares the cache)."""
    return _solve_jit(kin, fingers, targets, q_init, tol, iterations=iterations)


_fk = jax.jit(jax.vmap(fingertip_positions, in_axes=(None, 0)))


def _fk_targets(hand, n, seed, margin=0.0):
    """Fingertip centres of random postures (joints in the central 1 - 2 margin of the range)."""
    rng = np.random.default_rng(seed)
    lo, hi = hand.q_lo.ravel(), hand.q_hi.ravel()
    q16 = rng.uniform(lo + margin * (hi - lo), hi - margin * (hi - lo), size=(n, hand.dof))
    tips = np.asarray(_fk(hand.kin, jnp.asarray(q16)))
    fingers = rng.integers(0, hand.n_fingers, n)
    return (
        fingers,
        tips[np.arange(n), fingers],
        q16.reshape(n, hand.n_fingers, hand.n_joints)[np.arange(n), fingers],
    )


def _within_limits(hand, fingers, q):
    """Limits as represented in the working dtype of ``q``."""
    lo, hi = hand.q_lo.astype(q.dtype)[fingers], hand.q_hi.astype(q.dtype)[fingers]
    return np.all((q >= lo) & (q <= hi))


@pytest.mark.parametrize("name", ["lms", "allegro"])
def test_reachable_targets_are_solved(request, name):
    hand = request.getfixturevalue(name)
    fingers, targets, _ = _fk_targets(hand, N_TARGETS, seed=0)
    result = _solve(hand.kin, jnp.asarray(fingers), jnp.asarray(targets, jnp.float32))
    q = np.asarray(result.q)
    assert q.dtype == np.float32
    assert result.success.mean() >= MIN_SUCCESS, float(result.success.mean())
    assert _within_limits(hand, fingers, q)
    # success is exactly residual < tol, and the residual is the true fingertip distance
    tips = np.asarray(
        jax.vmap(lambda f, q: finger_tip(hand.kin, f, q))(jnp.asarray(fingers), result.q)
    )
    np.testing.assert_allclose(np.linalg.norm(tips - targets, axis=-1), result.residual, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(result.success), np.asarray(result.residual) < TOL)


def test_unreachable_targets_fail_within_limits(lms):
    rng = np.random.default_rng(1)
    directions = rng.normal(size=(N_SMALL, 3))
    distances = np.resize([0.5, 1e3, 1e10, np.inf], N_SMALL)[:, None]  # far: float32 overflow
    targets = lms.grasp_centre + distances * directions / np.linalg.norm(
        directions, axis=1, keepdims=True
    )
    fingers = rng.integers(0, 4, N_SMALL)
    result = _solve(lms.kin, jnp.asarray(fingers), jnp.asarray(targets, jnp.float32))
    assert not np.any(result.success)
    assert np.all(np.asarray(result.residual) > 0.3)
    assert np.all(np.isfinite(np.asarray(result.q))) and _within_limits(
        lms, fingers, np.asarray(result.q)
    )


def test_tolerance_is_traced(lms):
    fingers, targets, _ = _fk_targets(lms, N_SMALL, seed=2)
    args = (lms.kin, jnp.asarray(fingers), jnp.asarray(targets, jnp.float32))
    strict = _solve(*args, tol=0.0)
    loose = _solve(*args, tol=1e-2)
    before = _solve_jit._cache_size()
    _solve(*args, tol=3e-3)
    assert _solve_jit._cache_size() == before
    assert np.all(np.asarray(loose.success)) and not np.any(np.asarray(strict.success))


def test_warm_start_tracks_a_moving_target(lms):
    """A target moved by a small joint-space step is solved from a warm start without a jump."""
    fingers, targets, q_true = _fk_targets(lms, N_SMALL, seed=3, margin=0.2)
    f = jnp.asarray(fingers)
    first = _solve(lms.kin, f, jnp.asarray(targets, jnp.float32))
    q_next = q_true + np.random.default_rng(4).uniform(-0.02, 0.02, q_true.shape)
    moved_targets = jax.vmap(lambda fi, q: finger_tip(lms.kin, fi, q))(
        f, jnp.asarray(q_next, jnp.float32)
    )
    moved = _solve(lms.kin, f, moved_targets, first.q)
    assert np.all(np.asarray(first.success)) and np.all(np.asarray(moved.success))
    jump = np.abs(np.asarray(moved.q) - np.asarray(first.q)).max(axis=1)
    assert np.percentile(jump, 95) < 0.1  # rad, for joint steps of at most 0.02 rad


def test_implicit_derivative_matches_finite_differences(lms):
    with jax.enable_x64(True):
        fingers, targets, _ = _fk_targets(lms, 16, seed=4, margin=0.25)
        f, t = jnp.asarray(fingers), jnp.asarray(targets)
        base = _solve(lms.kin, f, t, jnp.asarray(lms.q_mid[fingers]), iterations=60)
        assert np.all(np.asarray(base.success))

        def q_of(t):
            return _solve(lms.kin, f, t, base.q, iterations=60).q

        jac = np.asarray(jax.jacfwd(q_of)(t))  # (K, J, K, 3)
        jac = jac[np.arange(16), :, np.arange(16)]  # (K, J, 3)
        steps = FD_STEP * np.eye(3)
        fd = np.stack([(q_of(t + s) - q_of(t - s)) / (2 * FD_STEP) for s in steps], axis=-1)
        np.testing.assert_allclose(jac, fd, rtol=FD_RTOL, atol=FD_ATOL)
        # and the fingertip follows the target: J(q) dq/dtarget = I
        tip_jac = np.asarray(jax.vmap(lambda fi, q: finger_tip_jacobian(lms.kin, fi, q))(f, base.q))
        np.testing.assert_allclose(tip_jac @ jac, np.broadcast_to(np.eye(3), (16, 3, 3)), atol=1e-8)


def test_hand_ik_matches_finger_ik(lms):
    fingers, targets, _ = _fk_targets(lms, N_SMALL, seed=5)
    batched = _solve(lms.kin, jnp.asarray(fingers), jnp.asarray(targets, jnp.float32))
    single = finger_ik(lms.kin, int(fingers[3]), jnp.asarray(targets[3], jnp.float32))
    # Batched and single are different float32 programs (fusion, FMA contraction): ~10 ulp apart.
    np.testing.assert_allclose(np.asarray(batched.q[3]), np.asarray(single.q), atol=1e-5)


def test_mid_range_warm_start_without_the_mid_seed_runs_the_same_seeds(lms):
    # The evaluator's IK: q_init at mid-range takes the mid-range seed's place (4 seeds, not 5).
    fingers, targets, _ = _fk_targets(lms, N_SMALL, seed=6)
    f, t = jnp.asarray(fingers), jnp.asarray(targets, jnp.float32)
    q_mid = jnp.asarray(0.5 * (lms.q_lo + lms.q_hi), jnp.float32)[f]
    # 3 iterations: short enough that the seed decides some targets
    five = hand_ik(lms.kin, f, t, q_mid, iterations=3)
    four = hand_ik(lms.kin, f, t, q_mid, iterations=3, mid_seed=False)
    np.testing.assert_array_equal(np.asarray(four.success), np.asarray(five.success))
    np.testing.assert_allclose(np.asarray(four.q), np.asarray(five.q), atol=1e-5)
    mid_only = hand_ik(lms.kin, f, t, q_mid, iterations=3, restarts=0)
    assert float(mid_only.success.mean()) < float(four.success.mean()) < 1.0

"""FK + Jacobian and finger IK throughput against batch size, beside MJX's full kinematics.

Run: ``python -m benchmarks.kinematics [--quick] [--hand lms]``. Compile time is reported apart
from run time (median of repeats); results go to ``benchmarks/results/kinematics-<platform>.json``.
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks._common import print_table, save, time_jitted
from jaxgrasp.hand import fingertip_jacobians, fingertip_positions, load_hand
from jaxgrasp.ik import finger_ik


def _postures(hand, n: int, seed: int = 0) -> jax.Array:
    rng = np.random.default_rng(seed)
    return jnp.asarray(
        rng.uniform(hand.q_lo.ravel(), hand.q_hi.ravel(), (n, hand.dof)), jnp.float32
    )


def _mjx_kinematics(hand):
    from mujoco import mjx

    model = hand.mjx_model
    data = mjx.make_data(model)
    index = jnp.asarray(hand.qpos_index.ravel())
    qpos0 = jnp.asarray(hand.mj_model.qpos0, jnp.float32)

    def one(q16):
        d = data.replace(qpos=qpos0.at[index].set(q16))
        return mjx.kinematics(model, d).xpos

    return jax.vmap(one)


def run(hand_name: str, sizes: list[int], repeats: int) -> list[dict]:
    hand = load_hand(hand_name)
    kin = hand.kin
    fk_jac = jax.vmap(lambda q: (fingertip_positions(kin, q), fingertip_jacobians(kin, q)))
    ik = jax.vmap(lambda f, t: finger_ik(kin, f, t))
    mjx_fk = _mjx_kinematics(hand)
    rows = []
    for n in sizes:
        q16 = _postures(hand, n)
        fingers = jnp.asarray(np.random.default_rng(1).integers(0, hand.n_fingers, n))
        targets = fk_jac(q16)[0][jnp.arange(n), fingers]
        for kind, fn, args in (
            ("fk+jac (4 fingers)", fk_jac, (q16,)),
            ("mjx.kinematics", mjx_fk, (q16,)),
            ("finger_ik", ik, (fingers, targets)),
        ):
            t = time_jitted(fn, *args, repeats=repeats)
            rows.append(
                {
                    "hand": hand_name,
                    "kind": kind,
                    "batch": n,
                    "compile_s": t["compile_s"],
                    "run_s": t["run_s"],
                    "items_per_s": n / t["run_s"],
                }
            )
        ours, ref = rows[-3], rows[-2]
        ours["vs_mjx"] = ref["run_s"] / ours["run_s"]
        success = float(t["out"].success.mean())  # t: finger_ik's, the loop's last
        rows[-1]["success"] = success
    return rows


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="batch sizes up to 1e4")
    parser.add_argument("--hand", action="append", help="hand name(s); default lms and allegro")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args(argv)
    sizes = [100, 1_000, 10_000] if args.quick else [100, 1_000, 10_000, 100_000, 1_000_000]
    rows = [
        row for name in (args.hand or ["lms", "allegro"]) for row in run(name, sizes, args.repeats)
    ]
    print_table(
        rows, ["hand", "kind", "batch", "compile_s", "run_s", "items_per_s", "vs_mjx", "success"]
    )
    path = save("kinematics", {"quick": args.quick, "rows": rows})
    print(f"saved {path}")


if __name__ == "__main__":
    main()

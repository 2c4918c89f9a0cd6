"""Population evaluator throughput against N, beside the NumPy/SciPy reference evaluator.

Run: ``python -m benchmarks.evaluate [--quick]``. For each N (1e2 … 1e6; ``--quick``: up to
1e4) ``jit(vmap(fitness.evaluate_one))`` on the paper's cylinder problem, LMS hand, float32,
chromosomes drawn as the GA draws them: compile time apart from run time (median of repeats),
evaluations/s, XLA's FLOP estimate per evaluation (`Lowered.cost_analysis`; a while-loop body
counts once, so it is a lower bound), the achieved fraction of the device's fp32 peak (GPUs
listed in `FP32_PEAK`), peak memory. Above `UNCHUNKED_MAX` the batch runs in equal chunks of
at most `UNCHUNKED_MAX` rows through `lax.map` (`sharding.chunked`); chunked and unchunked
results are compared at the largest unchunked N (`check_chunked` says what "equal" means in
float32). At one N (`STAGE_N`) each stage of the evaluation runs alone on the full
evaluation's intermediate values (`stage_times`): where the time goes. The reference
evaluator (`benchmarks/reference.py`, a Python loop over grasps) runs on a few hundred of the
same grasps in the same process: ``speedup`` is the ratio of the rates.
JSON: ``results/evaluate-<platform>.json``.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks._common import peak_memory, print_table, save, time_jitted
from benchmarks.reference import (
    ReferenceHand,
    ReferenceProblem,
    ReferenceScene,
    reference_evaluate,
)
from jaxgrasp import chromosome as chrom
from jaxgrasp import closure, fitness, forces, hand, ik, objects
from jaxgrasp.hand import load_hand
from jaxgrasp.objects import caps, make_object
from jaxgrasp.problem import make_problem
from jaxgrasp.records import versions
from jaxgrasp.sharding import chunked

#: Dense fp32 peak (FLOP/s, no tensor cores) by device kind substring.
FP32_PEAK = {"H100": 67e12, "H200": 67e12}
#: Largest batch run as one vmap; larger ones run in equal chunks of at most this size. On the
#: CPU an unchunked batch of 1e4 once hung in XLA (threads idle in futex waits; jax 0.10.2,
#: sessions ago, before the IK and clearance rewrite) and the bound was 4096 until session 17:
#: 1e4 has run unchunked since (dozens of runs), while `lax.map` chunks cost the CPU a quarter
#: of the rate (4.4e4 against 5.8e4 evaluations/s at 1e4, one process, same grasps).
UNCHUNKED_MAX = {"cpu": 10_000}.get(jax.default_backend(), 100_000)
CHUNK_RTOL = 1e-4  # chunked vs unchunked float fields
CHUNK_AGREEMENT = 0.999  # fraction of each float field's elements within CHUNK_RTOL
QP_FIELDS = ("fitness", "t1", "costs", "forces")  # compared only where the QP is solved
#: Largest fraction of rows whose other reasons differ between chunked and unchunked runs: a
#: test decided at its threshold by round-off (an IK residual at its tolerance).
MAX_REASON_FLIPS = 1e-3
#: Normalisation bounds (T_min, T_max): fixed, they change no work and skip an estimate.
T_BOUNDS = ((0.0, 0.0, 0.0), (1.0, 0.1, 10.0))
#: Batch of the stage breakdown (the CPU's unchunked maximum there).
STAGE_N = min(UNCHUNKED_MAX, 100_000)


def cylinder_problem(hand):
    """The paper's cylinder (end caps forbidden) at the hand's grasp centre."""
    obj = make_object("cylinder", pos=hand.grasp_centre, forbidden=(caps(),))
    return make_problem(hand, obj, t_bounds=T_BOUNDS)


def population(problem, n: int, seed: int = 0) -> jax.Array:
    """`n` chromosomes as the GA's initial draw samples them. Shape: (n, 7)."""
    return chrom.sample(jax.random.key(seed), problem.obj.shape, n, problem.gene_lo,
                        problem.gene_hi, problem.nominal_angles, problem.angle_spread)


def batched(x, problem):
    """`fitness.evaluate_one` over the rows of `x` (the kernel every row runs)."""
    return jax.vmap(fitness.evaluate_one, in_axes=(None, 0))(problem, x)


def evaluator(chunk: int | None):
    """`(problem, x) -> Evaluation`, unchunked or in `chunk`-row `lax.map` steps."""
    if chunk is None:
        return lambda problem, x: batched(x, problem)
    return lambda problem, x: chunked(batched, x, problem, chunk_size=chunk)


def peak_flops() -> float | None:
    kind = jax.devices()[0].device_kind
    return next((v for k, v in FP32_PEAK.items() if k in kind), None)


def xla_flops(fn, *args) -> float:
    """XLA's FLOP estimate of `jit(fn)(*args)` (NaN where the backend gives none)."""
    cost = jax.jit(fn).lower(*args).cost_analysis()
    if isinstance(cost, list | tuple):  # older jax: one dict per computation
        cost = cost[0] if cost else None
    return float((cost or {}).get("flops", float("nan")))


def measure(problem, n: int, repeats: int, chunk_max: int = UNCHUNKED_MAX) -> dict:
    """Compile and run times, rate, FLOPs and memory of one batch size."""
    x = population(problem, n)
    chunk = None if n <= chunk_max else -(-n // -(-n // chunk_max))  # least padding
    fn = evaluator(chunk)
    rows = chunk or n  # a lax.map body counts once: estimate on one unchunked chunk
    flops = xla_flops(evaluator(None), problem, x[:rows]) * n / rows
    t = time_jitted(fn, problem, x, repeats=repeats)
    rate = n / t["run_s"]
    peak = peak_flops()
    return {
        "batch": n, "chunk": chunk, "compile_s": t["compile_s"], "run_s": t["run_s"],
        "evals_per_s": rate, "flops_per_eval": flops / n, "flops_per_s": flops / t["run_s"],
        "fp32_peak_fraction": flops / t["run_s"] / peak if peak else None,
        "loadavg": os.getloadavg()[0], **peak_memory(),
    }


def stage_times(problem, n: int, repeats: int) -> list[dict]:
    """Run time of each stage of `fitness.evaluate_one` alone, batched over `n` grasps.

    Each stage takes the full evaluation's intermediate values (contacts, postures), so it
    does the same work as inside the evaluation; XLA fuses across stages there, so the parts
    need not add up to the whole.
    """
    x = population(problem, n)
    ev = jax.jit(evaluator(None))(problem, x)
    kin, fingers, obj = problem.kin, problem.fingers, problem.obj
    radius = jnp.asarray(kin.tip_radius, x.dtype)[fingers]
    targets = ev.contacts_hand + radius[None, :, None] * ev.normals_hand
    touching = jnp.zeros(problem.q_rest.shape[0], bool).at[fingers].set(True)
    wrench, com = fitness.external_wrench(problem)
    q_mid = 0.5 * (jnp.asarray(kin.q_lo, x.dtype) + jnp.asarray(kin.q_hi, x.dtype))
    per_grasp = {
        "decode (3 ray casts)": (lambda x: fitness.decode(problem, x), x),
        "finger IK (3 fingers)": (lambda t: jax.vmap(lambda f, ti: ik.finger_ik(
            kin, f, ti, q_mid[f], iterations=problem.ik_iterations, tol=problem.ik_tol))(
                fingers, t), targets),
        "clearances (capsules)": (lambda q: fitness.clearances(
            problem, q.reshape(problem.q_rest.shape), touching), ev.q_full),
        "forbidden regions": (lambda p, nn: jax.vmap(
            lambda a, b: objects.forbidden_mask(obj, a, b))(p, nn),
            ev.contacts_object, ev.normals_object),
        "force closure": (lambda p, nn: closure.force_closure(p, -nn, obj.mu),
                          ev.contacts_hand, ev.normals_hand),
        "force QP": (lambda p, nn: forces.contact_forces(p, -nn, obj.mu, wrench, com,
                                                         config=problem.force_config),
                     ev.contacts_hand, ev.normals_hand),
        "Jacobians + manipulability": (lambda q: jax.vmap(lambda f, qi: hand.manipulability(
            hand.finger_tip_jacobian(kin, f, qi)))(fingers, q), ev.q),
        "whole evaluation": (lambda x: fitness.evaluate_one(problem, x), x),
    }
    rows = []
    for name, (fn, *args) in per_grasp.items():
        t = time_jitted(jax.vmap(fn), *args, repeats=repeats)
        rows.append({"stage": name, "batch": n, "compile_s": t["compile_s"],
                     "run_s": t["run_s"], "per_s": n / t["run_s"]})
    whole = rows[-1]["run_s"]
    for row in rows:
        row["fraction_of_whole"] = row["run_s"] / whole
    return rows


def check_chunked(problem, n: int) -> dict:
    """Assert chunked (4 chunks) and unchunked results equal; returns what differed.

    Each batch shape is compiled on its own, so rows are not bit-identical: float32 round-off,
    amplified by the iterative IK and QP, moves some values and decides the QP status of some
    near-infeasible grasps. Asserted: identical feasibility; the rows whose other reasons differ
    (a test decided by round-off at its threshold) are counted by reason, at most
    MAX_REASON_FLIPS of the rows; QP verdicts that differ are counted.
    Checked and recorded (``within``, not asserted, so that a run keeps its timings): on the
    rows with identical reasons, at least CHUNK_AGREEMENT of each float field's elements
    within CHUNK_RTOL (the QP's `QP_FIELDS` where it is solved: an infeasible QP reports its
    last iterate). Returns the counts, agreeing fractions, largest gaps and verdicts.
    """
    x = population(problem, n, seed=1)
    whole = jax.jit(evaluator(None))(problem, x)
    parts = jax.jit(evaluator(n // 4))(problem, x)
    np.testing.assert_array_equal(whole.feasible, parts.feasible)
    qp_bits = fitness.REASON_BIT["qp_infeasible"] | fitness.REASON_BIT["qp_not_converged"]
    r_whole, r_parts = np.asarray(whole.reasons), np.asarray(parts.reasons)
    flipped = (r_whole ^ r_parts) & ~qp_bits
    reasons_differing = {name: int(np.count_nonzero(flipped & bit))
                         for name, bit in fitness.REASON_BIT.items() if np.any(flipped & bit)}
    assert np.count_nonzero(flipped) <= MAX_REASON_FLIPS * n, reasons_differing
    same = r_whole == r_parts
    solved = same & (np.asarray(whole.qp_status) == forces.SOLVED)
    fields = {}
    for name, a, b in zip(whole._fields, whole, parts, strict=True):
        rows = solved if name in QP_FIELDS else same
        a, b = np.asarray(a)[rows], np.asarray(b)[rows]
        if not np.issubdtype(a.dtype, np.floating):
            np.testing.assert_array_equal(a, b, err_msg=name)
            continue
        close = np.isclose(a, b, rtol=CHUNK_RTOL, atol=CHUNK_RTOL) | (a == b)
        with np.errstate(invalid="ignore"):  # inf - inf
            gap = np.abs(a - b) / np.maximum(np.abs(a), 1.0)
        agreeing = float(close.mean()) if close.size else 1.0
        fields[name] = {"agreeing": agreeing, "within": agreeing >= CHUNK_AGREEMENT,
                        "max_relative_gap": float(np.max(gap[np.isfinite(gap)], initial=0.0))}
    return {"qp_verdicts_differing": int(np.sum(~same)), "reasons_differing": reasons_differing,
            "fields": fields,
            "float_fields_within": all(f["within"] for f in fields.values())}


def reference_rate(hand, problem, n: int) -> dict:
    """Grasps/s of the reference evaluator (Python loop) on `n` of the benchmark's grasps."""
    ref_problem = ReferenceProblem.from_problem(problem)
    ref_hand, scene = ReferenceHand(hand), ReferenceScene(hand, ref_problem)
    x = np.asarray(population(problem, n), np.float64)
    start = time.perf_counter()
    results = [reference_evaluate(ref_hand, ref_problem, xi, scene) for xi in x]
    elapsed = time.perf_counter() - start
    return {"grasps": n, "run_s": elapsed, "evals_per_s": n / elapsed,
            "feasible_fraction": float(np.mean([r["feasible"] for r in results])),
            "loadavg": os.getloadavg()[0]}


def fresh_compilation_cache() -> None:
    """A compilation cache in a new temporary folder: every program's first compile is real
    (and timed), the chunked check's second compile of a measured program is a cache hit."""
    jax.config.update("jax_compilation_cache_dir", tempfile.mkdtemp(prefix="jaxgrasp-bench-"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="N up to 1e4, 100 reference grasps")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--sizes", type=lambda s: [int(float(v)) for v in s.split(",")],
                        help="batch sizes, e.g. 1e3,1e6 (default 1e2 ... 1e4 quick, 1e6 full)")
    parser.add_argument("--chunk-max", type=int, default=UNCHUNKED_MAX,
                        help=f"largest unchunked batch (default {UNCHUNKED_MAX} here)")
    args = parser.parse_args(argv)
    fresh_compilation_cache()
    sizes = args.sizes or ([100, 1_000, 10_000] if args.quick
                           else [100, 1_000, 10_000, 100_000, 1_000_000])
    hand = load_hand("lms")
    problem = cylinder_problem(hand)
    rows = []
    for n in sizes:
        rows.append(measure(problem, n, args.repeats, args.chunk_max))
        print(f"N = {n}: compile {rows[-1]['compile_s']:.1f} s, "
              f"{rows[-1]['evals_per_s']:.3g} evaluations/s", flush=True)
    stages = stage_times(problem, min(STAGE_N, max(sizes)), args.repeats)
    print_table(stages, ["stage", "batch", "compile_s", "run_s", "per_s", "fraction_of_whole"])
    check_n = min(max(sizes), UNCHUNKED_MAX)
    check = check_chunked(problem, check_n)
    ref = reference_rate(hand, problem, 100 if args.quick else 300)
    best = max(rows, key=lambda r: r["evals_per_s"])
    for row in rows:
        row["speedup_vs_reference"] = row["evals_per_s"] / ref["evals_per_s"]
    print_table(rows, ["batch", "chunk", "compile_s", "run_s", "evals_per_s", "flops_per_eval",
                       "fp32_peak_fraction", "speedup_vs_reference", "loadavg"])
    print(f"reference: {ref['evals_per_s']:.3g} grasps/s; best speedup "
          f"{best['speedup_vs_reference']:.3g}x at N = {best['batch']}; chunked == unchunked "
          f"at N = {check_n} ({check['qp_verdicts_differing']} QP verdicts differ, other reasons "
          f"{check['reasons_differing'] or 'none'}; least agreeing "
          f"float field {min(f['agreeing'] for f in check['fields'].values()):.4f})")
    outside = [name for name, f in check["fields"].items() if not f["within"]]
    if outside:
        print(f"WARNING: fewer than {CHUNK_AGREEMENT} of {outside} within {CHUNK_RTOL} "
              "between chunked and unchunked batches")
    payload = {"quick": args.quick, "chunk_max": args.chunk_max, "versions": versions(),
               "problem": "cylinder, LMS, float32",
               "rows": rows, "stages": stages, "reference": ref,
               "chunked_check": {"batch": check_n, "chunks": 4, "rtol": CHUNK_RTOL, **check}}
    print(f"saved {save('evaluate', payload)}")
    return payload


if __name__ == "__main__":
    main()

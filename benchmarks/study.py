"""Tolerance-study throughput: the batched simulator against the single-plant emulator, and
one Dask worker against two.

* ``single_rt_factor``: ``ActuatorLoop.tick`` (the single-plant emulator), PID with the
  paper's gains on a +-10 deg, 0.5 Hz square wave, simulated seconds per wall second (best
  of ``--repeats``), as ``benchmarks/sim_speed.py`` measures it.
* ``batched_rt_factor_per_core``: ``sim_obc.batch.BatchLoop`` advancing ``--plants`` plants
  (a spread of inertia, friction, backlash, torque constant and gains, each with its own noise
  seed) on the same reference in one process (one core), telemetry kept at 500 Hz: aggregate
  simulated seconds (plants x duration) per wall second, best of ``--repeats``, the kernel
  compiled beforehand. Target: >= 5000.
* ``speedup_2_workers``: the same batched simulation cut into ``--tasks`` Dask tasks, run on
  a LocalCluster of one worker process and then of two (single-threaded workers, the kernel
  loaded on each first): aggregate rate with two over the rate with one.
* also printed (not on the last line): the end-to-end rate of a study, the simulation plus
  the bench's analysis of every test (``studies/paper_tolerances.toml``'s tests on a few
  samples, in this process).

The last line is exactly
``batched_rt_factor_per_core=<x> single_rt_factor=<x> speedup_2_workers=<x>``.

Usage: ``python benchmarks/study.py [--plants 200] [--sim-seconds 10] [--repeats 3]
[--tasks 8] [--study-samples 4]``
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

# this script is benchmarks/study.py: its folder must not shadow the study package
_HERE = str(Path(__file__).resolve().parent)
sys.path[:] = [p for p in sys.path if p and str(Path(p).resolve()) != _HERE]

# one BLAS thread, as Dask gives its workers: the analysis' small least-squares fits are many
# times slower with OpenBLAS threads fighting over two cores
for _name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from sim_obc.batch import HAVE_NUMBA, BatchLoop  # noqa: E402
from sim_obc.loop import ActuatorLoop  # noqa: E402
from sim_obc.params import Params, load_params  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
RATE_HZ = 2000.0


def reference(sim_seconds: float) -> np.ndarray:
    """+-10 deg, 0.5 Hz square wave at the control rate (as benchmarks/sim_speed.py)."""
    n = round(sim_seconds * RATE_HZ)
    half = round(RATE_HZ / (2 * 0.5))
    return np.where((np.arange(n) // half) % 2 == 0, 10.0, -10.0)


def spread(n: int, seed: int = 0) -> list[Params]:
    """``n`` actuators off the line: a tolerance spread of the paper's parameters, PID."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        out.append(
            load_params(
                overrides={
                    "seed": seed * 100_000 + i,
                    "mechanics.j_fin_kg_m2": float(rng.normal(1.5e-2, 1.5e-3)),
                    "mechanics.friction_tf_nm": float(rng.uniform(8.0, 12.0)),
                    "mechanics.backlash_deg": float(rng.uniform(0.1, 0.3)),
                    "motor.torque_constant_nm_per_a": float(rng.normal(0.026, 0.0013)),
                    "controller.kp_v_per_deg": 1.5,
                    "controller.ki_v_per_deg_s": float(rng.uniform(0.05, 0.15)),
                    "controller.kd_v_s_per_deg": 0.1,
                }
            )
        )
    return out


def single_rt_factor(sim_seconds: float, repeats: int) -> float:
    params = load_params()
    refs = reference(sim_seconds).tolist()
    best = float("inf")
    for _ in range(repeats):
        loop = ActuatorLoop(params)
        loop.configure(
            controller="pid", kp=1.5, ki=0.1, kd=0.1, output_limit_v=2.5, feedback="encoder"
        )
        loop.reset()
        tick = loop.tick
        t0 = time.perf_counter()
        for ref in refs:
            tick(ref, True)
        best = min(best, time.perf_counter() - t0)
    return sim_seconds / best


def batched_run(n_plants: int, sim_seconds: float, seed: int) -> tuple[float, float]:
    """(simulated plant-seconds, wall seconds) of one batched run (construction included)."""
    ref = reference(sim_seconds)
    t0 = time.perf_counter()
    batch = BatchLoop(spread(n_plants, seed))
    batch.run(ref, record_every=4)
    return n_plants * sim_seconds, time.perf_counter() - t0


def warm_up() -> bool:
    """Compile (or load from the cache) the kernel in this process."""
    BatchLoop(spread(1)).run(reference(0.01))
    return HAVE_NUMBA


def batched_rt_factor(n_plants: int, sim_seconds: float, repeats: int) -> float:
    warm_up()
    ref = reference(sim_seconds)
    plants = spread(n_plants)
    best = float("inf")
    for _ in range(repeats):
        batch = BatchLoop(plants)
        t0 = time.perf_counter()
        batch.run(ref, record_every=4)
        best = min(best, time.perf_counter() - t0)
    return n_plants * sim_seconds / best


def cluster_rate(workers: int, tasks: int, n_plants: int, sim_seconds: float) -> float:
    """Aggregate simulated s per wall s of ``tasks`` batched runs on ``workers`` workers."""
    from study.distributed import dask_client

    with dask_client(workers=workers) as client:
        client.wait_for_workers(workers)
        client.run(warm_up)
        t0 = time.perf_counter()
        futures = [
            client.submit(batched_run, n_plants, sim_seconds, seed, pure=False)
            for seed in range(tasks)
        ]
        simulated = sum(f.result()[0] for f in futures)
        return simulated / (time.perf_counter() - t0)


def study_rate(samples: int) -> tuple[float, float]:
    """(simulated s per wall s, wall s per sample) of the example study's tests, analysis
    included, in this process."""
    from study.run import run_batch, simulated_s_per_sample
    from study.spec import load_study

    study = load_study(ROOT / "studies" / "paper_tolerances.toml")
    run_batch(study, [0])  # warm up
    t0 = time.perf_counter()
    run_batch(study, list(range(samples)))
    wall = time.perf_counter() - t0
    return samples * simulated_s_per_sample(study) / wall, wall / samples


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--plants", type=int, default=200, help="plants in the batch")
    parser.add_argument("--sim-seconds", type=float, default=10.0, help="simulated time per run")
    parser.add_argument("--repeats", type=int, default=3, help="runs (best is kept)")
    parser.add_argument("--tasks", type=int, default=8, help="Dask tasks (each --plants / 4)")
    parser.add_argument(
        "--study-samples", type=int, default=4, help="samples of the end-to-end study run"
    )
    args = parser.parse_args(argv)
    cores = os.cpu_count() or 1
    print(
        f"numba: {'yes' if HAVE_NUMBA else 'NO (plain-Python kernel)'}; {cores} cores; "
        f"+-10 deg 0.5 Hz square wave, PID, {RATE_HZ:g} Hz control, 10 kHz integration"
    )
    single = single_rt_factor(args.sim_seconds, args.repeats)
    print(f"  single-plant emulator (ActuatorLoop.tick): {single:8.1f} simulated s per wall s")
    batched = batched_rt_factor(args.plants, args.sim_seconds, args.repeats)
    print(
        f"  batched simulator, {args.plants} plants, one core: {batched:8.1f} simulated s per "
        f"wall s ({batched / single:.1f}x single; target 5000)"
    )
    task_plants = max(1, args.plants // 4)
    one = cluster_rate(1, args.tasks, task_plants, args.sim_seconds)
    two = cluster_rate(2, args.tasks, task_plants, args.sim_seconds)
    print(
        f"  Dask LocalCluster, {args.tasks} tasks of {task_plants} plants x "
        f"{args.sim_seconds:g} s: 1 worker {one:8.1f}, 2 workers {two:8.1f} simulated s per "
        f"wall s"
    )
    if args.study_samples > 0:
        rate, per_sample = study_rate(args.study_samples)
        print(
            f"  end to end (studies/paper_tolerances.toml's tests, analysis included, one "
            f"core): {rate:8.1f} simulated s per wall s, {per_sample:.2f} s per sample"
        )
    print(
        f"batched_rt_factor_per_core={batched:.1f} single_rt_factor={single:.1f} "
        f"speedup_2_workers={two / one:.2f}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

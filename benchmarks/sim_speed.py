"""Real-time factor of the emulated actuator's control loop (in-process, one core).

Runs ``ActuatorLoop.tick`` with the PID (paper's gains) on a +-10 deg, 0.5 Hz square wave for
each driver model and prints simulated seconds per wall second. The last line is exactly
``realtime_factor_averaged=<x> realtime_factor_switching=<x>``.

Usage: ``python benchmarks/sim_speed.py [--sim-seconds 20] [--repeats 3]``
"""

from __future__ import annotations

import argparse
import time

from sim_obc.loop import ActuatorLoop
from sim_obc.params import load_params


def realtime_factor(driver_model: str, sim_seconds: float, repeats: int) -> tuple[float, float]:
    """Best-of-``repeats`` real-time factor and the matching wall time per tick (us)."""
    params = load_params(overrides={"driver.model": driver_model})
    rate = params.firmware.control_rate_hz
    n = round(sim_seconds * rate)
    half_period_ticks = round(rate / (2 * 0.5))
    refs = [10.0 if (k // half_period_ticks) % 2 == 0 else -10.0 for k in range(n)]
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
    return sim_seconds / best, best / n * 1e6


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sim-seconds", type=float, default=20.0, help="simulated time per run")
    parser.add_argument("--repeats", type=int, default=3, help="runs per model (best is kept)")
    args = parser.parse_args(argv)
    params = load_params()
    print(
        f"ActuatorLoop.tick, PID on a +-10 deg 0.5 Hz square wave, "
        f"{params.firmware.control_rate_hz:g} Hz control, {params.firmware.substeps} substeps "
        f"({params.firmware.control_rate_hz * params.firmware.substeps:g} Hz integration), "
        f"{args.sim_seconds:g} s simulated, best of {args.repeats}"
    )
    factors = {}
    for model in ("averaged", "switching"):
        factor, us_per_tick = realtime_factor(model, args.sim_seconds, args.repeats)
        factors[model] = factor
        print(f"  {model:9s}: {us_per_tick:6.2f} us/tick  real-time factor {factor:7.1f}x")
    print(
        f"realtime_factor_averaged={factors['averaged']:.1f} "
        f"realtime_factor_switching={factors['switching']:.1f}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

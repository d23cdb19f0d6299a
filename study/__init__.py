"""Tolerance studies: thousands of emulated benches (``sim-obc study STUDY.toml``).

Parameter distributions over any ``sim_obc`` parameter, campaign tests run on each sample
with the batched simulator (``sim_obc.batch``) and analysed with the bench's own definitions
and limits (``bench.analysis``, ``bench.experiments``, ``bench.campaign``), on Dask.

This package may import both ``sim_obc`` and ``bench``; neither imports it (the
import-linter contracts in pyproject.toml). ``sim-obc study`` reaches it through the
``sim_obc.commands`` entry point, so the emulator's code never names it.
"""

"""Package boundaries of ARCHITECTURE.md, checked in fresh interpreters via sys.modules."""

from __future__ import annotations

import json
import pkgutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def modules_of(package: str) -> list[str]:
    path = ROOT / package
    names = [package]
    for info in pkgutil.walk_packages([str(path)], prefix=f"{package}."):
        names.append(info.name)
    return names


def loaded_after_import(module: str) -> set[str]:
    code = f"import json, sys, {module}; print(json.dumps(sorted(sys.modules)))"
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True
    ).stdout
    return set(json.loads(out))


@pytest.mark.parametrize("module", modules_of("protocol"))
def test_protocol_imports_neither_bench_nor_sim_obc_nor_io(module):
    loaded = loaded_after_import(module)
    assert not {m for m in loaded if m.split(".")[0] in {"bench", "sim_obc"}}
    assert not {m for m in loaded if m.split(".")[0] in {"serial", "textual", "mcap", "can"}}


@pytest.mark.parametrize(
    "module", [m for m in modules_of("bench") if not m.startswith("bench.tui")]
)
def test_headless_bench_never_imports_textual_or_sim_obc(module):
    loaded = loaded_after_import(module)
    assert "textual" not in loaded
    assert not {m for m in loaded if m.split(".")[0] == "sim_obc"}


@pytest.mark.parametrize("module", modules_of("sim_obc"))
def test_sim_obc_never_imports_bench(module):
    loaded = loaded_after_import(module)
    assert not {m for m in loaded if m.split(".")[0] == "bench"}


@pytest.mark.parametrize(
    "module", ["bench.sessionfile.reader", "bench.sessionfile.recover", "bench.export"]
)
def test_session_readers_never_import_the_writer(module):
    loaded = loaded_after_import(module)
    writing = {
        "bench.sessionfile.writer",
        "bench.sessionfile.encode",
        "bench.sessionfile.mcapwriter",
    }
    assert not writing & loaded


def test_the_link_knows_nothing_of_the_session_file():
    loaded = loaded_after_import("bench.link")
    assert not {m for m in loaded if m.startswith("bench.sessionfile")}


@pytest.mark.parametrize("module", ["sim_obc.cli", "sim_obc.batch", "bench.cli", "bench.campaign"])
def test_nothing_of_ours_imports_the_study_package(module):
    # sim-obc study is found through the sim_obc.commands entry point, loaded only when asked
    loaded = loaded_after_import(module)
    assert not {m for m in loaded if m.split(".")[0] == "study"}

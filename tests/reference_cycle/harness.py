"""Run lockstep cases through the frozen per-cycle code and through the current package.

The frozen side is an overlay: the current ``daemon/`` and ``drivers/`` trees copied into a
temporary ``sepa`` package with the files of ``frozen/`` laid over them, imported first on
``PYTHONPATH`` (the editable install's finder comes after the path finder). Each side runs in
its own interpreter (:mod:`tests.reference_cycle.record_runs`), so the two never share a
module. What is compared is what the loop hands the recorder: every cycle's record values and
every event, captured as the loop emits them (the log format is not part of the comparison).
"""

from __future__ import annotations

import json
import os
import pickle
import shutil
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
FROZEN = HERE / "frozen"


def frozen_files() -> list[Path]:
    """The frozen modules, relative to the source tree (daemon/…, drivers/…)."""
    return sorted(p.relative_to(FROZEN) for p in FROZEN.rglob("*.py"))


def build_overlay(dest: Path) -> Path:
    """A ``sepa`` package under ``dest``: the current tree with the frozen files over it; returns ``dest``."""
    pkg = dest / "sepa"
    ignore = shutil.ignore_patterns("__pycache__")
    shutil.copytree(REPO / "daemon", pkg, ignore=ignore)
    shutil.copytree(REPO / "drivers", pkg / "drivers", ignore=ignore)
    for rel in frozen_files():
        top, rest = rel.parts[0], Path(*rel.parts[1:])
        target = pkg / rest if top == "daemon" else pkg / "drivers" / rest
        shutil.copyfile(FROZEN / rel, target)
    return dest


def start_cases(cases: list[dict], out: Path, overlay: Path | None) -> subprocess.Popen:
    """Start one interpreter running ``cases`` (see record_runs) into ``out``; ``overlay``: the frozen side."""
    env = dict(os.environ)
    if overlay is not None:
        env["PYTHONPATH"] = str(overlay) + os.pathsep + env.get("PYTHONPATH", "")
        env["SEPA_EXPECT_OVERLAY"] = str(overlay)
    spec = out.with_suffix(".json")
    spec.write_text(json.dumps(cases))
    return subprocess.Popen(
        [sys.executable, str(HERE / "record_runs.py"), str(spec), str(out)],
        env=env,
        cwd=str(out.parent),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def run_both(cases: list[dict], tmp: Path) -> tuple[dict, dict]:
    """(frozen results, current results), each {case name: {"values": ndarray, "events": list}}."""
    overlay = build_overlay(tmp / "overlay")
    procs = {
        "frozen": start_cases(cases, tmp / "frozen.pkl", overlay),
        "current": start_cases(cases, tmp / "current.pkl", None),
    }
    results = {}
    for side, proc in procs.items():
        stdout, stderr = proc.communicate(timeout=900)
        if proc.returncode != 0:
            raise RuntimeError(f"the {side} side failed (exit {proc.returncode}):\n{stdout}\n{stderr}")
        results[side] = pickle.loads((tmp / f"{side}.pkl").read_bytes())
    return results["frozen"], results["current"]


def load_frozen(rel: str):
    """Import one frozen module (``rel`` like "daemon/signals.py") under its own name, next to the
    current one (it imports the current package for everything else)."""
    import importlib.util

    name = "sepa_frozen_" + rel.replace("/", "_").removesuffix(".py")
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, FROZEN / rel)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod  # dataclasses look their module up while the class is built
    spec.loader.exec_module(mod)
    return mod
